"""The Hydra configuration of rknn-torch, importable as ``rknn_torch.conf`` (see pyproject.toml)."""
