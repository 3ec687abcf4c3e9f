# TensorBoard event files, figures and a progress bar: the schema's defaults
# (rknn_torch/app/schema.py: LoggerConfig).
