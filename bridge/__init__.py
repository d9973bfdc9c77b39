"""The bridge: MAVLink links, per-robot state, vehicle time, windows, guidance commands, MCAP logs.

It knows MAVLink, time and files, and nothing of trust (see DESIGN.md).
"""
