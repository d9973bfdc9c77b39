"""The trust monitor's `trust-monitor` subcommands (live, replay), one module each, each with
`configure(parser)` and `run(args) -> int` like the bridge's (bridge/commands)."""
