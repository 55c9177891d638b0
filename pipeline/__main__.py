"""``python -m pipeline``: the Hydra entry point (see :mod:`pipeline.run`)."""

from pipeline.run import main

if __name__ == "__main__":
    main()
