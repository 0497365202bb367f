"""The decision log (docs/model.md is not involved): the MCAP writer and its process,
the hash chain, reading and verifying runs, recovering torn files."""
