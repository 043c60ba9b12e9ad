"""`python -m oaworkstation` runs the `oaw` command line."""

from oaworkstation.cli import main

if __name__ == "__main__":  # importing this module (multiprocessing spawn, pkgutil) must not start the program
    raise SystemExit(main())
