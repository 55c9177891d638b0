"""The four stages of a run, in data-flow order: each module opens with what it reads and writes.

``generate`` (drives: ``data/``) -> ``tune`` (optional, the genetic algorithm: ``tune/``,
``params/network.yaml``) -> ``track`` (estimates and run logs: ``estimates/``, ``logs/``,
``ros2/``) -> ``score`` (metrics, Table I, figures, ``report.md``; ``studies`` adds the
optional noise and speed-range studies). :mod:`pipeline.run` runs them in order;
``progress`` holds the progress bars they share.
"""
