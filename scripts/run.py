"""Run one configuration (or a sweep with -m): a thin Hydra wrapper over rknn_torch.app.runner.run.

python scripts/run.py                                   # three tanks, nominal, staircase
python scripts/run.py experiment=vdv_noise_staircase
python scripts/run.py -m controller.horizon=3,5,8 case=nominal,noise
"""

from __future__ import annotations

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

import rknn_torch.app.schema  # noqa: F401  (registers the structured-config schema)
from rknn_torch.app.compose import CONFIG_PATH
from rknn_torch.app.runner import run


@hydra.main(version_base="1.3", config_path=CONFIG_PATH, config_name="config")
def main(cfg: DictConfig) -> float:
    metrics = run(cfg, HydraConfig.get().runtime.output_dir)
    # The return value is what Hydra's sweepers optimise: the worst output's ISE.
    return max(m["ise"]["mean"] for m in metrics["outputs"].values())


if __name__ == "__main__":
    main()
