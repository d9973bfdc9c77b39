"""The operator's terminal prompt: commands, the console, and the protocol the live monitor implements."""
