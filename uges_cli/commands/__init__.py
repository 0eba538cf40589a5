"""One module per subcommand: each exposes a config dataclass and a function that does the work."""
