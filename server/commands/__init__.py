"""One module per ``cohaptic`` subcommand (see ``cohaptic.cli``)."""
