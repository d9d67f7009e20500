"""``python -m sir_pyg fit|validate|test|predict -c conf/<x>.yaml``."""

from sir_pyg.cli import console

if __name__ == "__main__":
    console()
