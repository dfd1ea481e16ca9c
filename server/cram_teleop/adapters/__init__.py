"""Adapters layer: one module per outside library (the Zenoh bus and its wire codec, ...).

Adapters may import core and control (through small Protocols), never each other's library
nor the app layer.
"""
