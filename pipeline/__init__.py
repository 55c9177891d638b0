"""MCAN experiment pipeline: Hydra stages and the City Scale Navigation simulator."""

import logging

log = logging.getLogger("pipeline")
