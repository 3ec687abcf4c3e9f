"""Pretrain the RK-NN weights offline on the nominal RK model: a thin Hydra wrapper over
rknn_torch.app.pretrain.pretrain.

python scripts/pretrain.py                              # three tanks, the schema's defaults
python scripts/pretrain.py plant=van_de_vusse pretrain.batch=256
python scripts/run.py controller.init=<printed checkpoint>   # warm start
"""

from __future__ import annotations

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

import rknn_torch.app.schema  # noqa: F401  (registers the run schema the groups share)
from rknn_torch.app.cli import check_pretrain, main, record_failure
from rknn_torch.app.compose import CONFIG_PATH
from rknn_torch.app.pretrain import pretrain


@hydra.main(version_base="1.3", config_path=CONFIG_PATH, config_name="pretrain")
def job(cfg: DictConfig) -> None:
    out_dir = HydraConfig.get().runtime.output_dir
    with record_failure(out_dir):
        pretrain(cfg, out_dir)


if __name__ == "__main__":
    main(job, "pretrain", check_pretrain)
