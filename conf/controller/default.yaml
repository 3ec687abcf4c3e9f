# The RK-NN controller (paper section 4): every default lives in the schema
# (rknn_torch/config.py: ControllerConfig and LMConfig, with the reason for each value beside it).
# Put here only what a variant changes, e.g. a file conf/controller/held.yaml with
#   preview: false
# selected by controller=held.
