"""The `armctl` command."""
