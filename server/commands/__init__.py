"""One module per ``cohaptic`` subcommand (see ``server.cli``)."""
