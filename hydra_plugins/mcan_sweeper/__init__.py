"""Hydra plugins of this project (Hydra loads sweepers from the ``hydra_plugins`` namespace only)."""
