"""App layer: wiring and lifetime only (settings, processes, start in order, stop in reverse).

Nothing here holds logic; importing a module of this package starts nothing.
"""
