"""The operator's Rerun view of the team: per-robot trust, the map, the team in 3-D, the event log.

Importing this package turns Rerun's Rust-side logging off (``RUST_LOG=off``): those lines go
straight to file descriptor 2 and would break the terminal prompt's line. Rust reads the variable
when ``rerun`` is first imported, so import this package before anything else imports ``rerun``.
"""
import os

os.environ["RUST_LOG"] = "off"
