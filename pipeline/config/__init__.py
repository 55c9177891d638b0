"""The run's settings: the typed schema of ``conf/``, the checks run before any stage, overrides.

``schema`` (the structured config Hydra fills), ``validate`` (every setting checked before the
first stage does work: one line naming file, key and value), ``overrides`` (the command-line
overrides a run was started with), ``networks`` (network parameter files and the trackers they
configure).
"""
