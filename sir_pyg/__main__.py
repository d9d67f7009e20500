"""``python -m sir_pyg fit|validate|test|predict -c conf/<x>.yaml``."""

from sir_pyg.cli import main

if __name__ == "__main__":
    main()
