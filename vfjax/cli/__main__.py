"""`python -m vfjax.cli`: the `vf` command without its console script."""

from vfjax.cli import main

main()
