"""One module per `python -m sfftac_jax` subcommand."""
