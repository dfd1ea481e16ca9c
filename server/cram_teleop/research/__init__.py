"""Research tools: the paper's figures, the damping comparison, workspace maps, session plots.

Offline only: nothing here runs in the server. The layering is that of `app` (it may use
core, control and the recorder adapter); nothing but `cram_teleop.app.research_cli` and the
tests import it. Plots use matplotlib with the Agg backend (PNG files, no display).
"""
