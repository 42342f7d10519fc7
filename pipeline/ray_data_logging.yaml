# Ray Data's default logging config with the console at ERROR: the run draws its own progress bar and
# summary. Everything still goes to Ray's session log files (ray-data.log). Used via RAY_DATA_LOGGING_CONFIG.
version: 1
disable_existing_loggers: false
formatters:
  ray:
    format: "%(asctime)s\t%(levelname)s %(filename)s:%(lineno)s -- %(message)s"
filters:
  console_filter:
    (): ray.data._internal.logging.HiddenRecordFilter
handlers:
  file:
    class: ray.data._internal.logging.SessionFileHandler
    formatter: ray
    filename: ray-data.log
  console:
    class: ray._private.log.PlainRayHandler
    formatter: ray
    level: ERROR
    filters: [console_filter]
  error_file:
    class: ray.data._internal.logging.SessionFileHandler
    formatter: ray
    filename: ray-data-errors.log
    level: ERROR
loggers:
  ray.data:
    level: DEBUG
    handlers: [file, console, error_file]
    propagate: false
