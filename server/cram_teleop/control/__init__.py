"""Control layer: the controller (one tick: inputs + state -> command + status) and the loop.

Imports only the core. Talks to the outside through small Protocols (`CommandSink`,
`StatusSink`) that the adapters implement.
"""
