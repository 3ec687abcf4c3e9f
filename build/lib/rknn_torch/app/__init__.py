"""The application layer: Hydra schema, runs, sweeps, TensorBoard, reports and pretraining — the only part of rknn-torch that imports Hydra."""
