"""The emacap command line: one module per subcommand; main.py wires them."""
