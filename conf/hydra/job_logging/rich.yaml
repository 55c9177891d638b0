# Console log lines through rich (they print above live progress bars instead of through
# them); the run folder's log file keeps the plain format.
version: 1
formatters:
  plain:
    format: '[%(asctime)s][%(name)s][%(levelname)s] - %(message)s'
  bare:
    format: '%(message)s'
handlers:
  console:
    class: rich.logging.RichHandler
    formatter: bare
    show_path: false
    markup: false
  file:
    class: logging.FileHandler
    formatter: plain
    filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
root:
  level: INFO
  handlers: [console, file]
disable_existing_loggers: false
