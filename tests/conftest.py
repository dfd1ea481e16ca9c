"""Suite-wide settings.

Controllers and servers started by the tests do not record sessions into ./data (the
recorder has its own tests, which turn it on explicitly); CRAM_RECORD is inherited by every
subprocess a test starts.
"""

import os

os.environ.setdefault("CRAM_RECORD", "false")
