"""Run one configuration (or a sweep with -m): a thin Hydra wrapper over rknn_torch.app.runner.run.

python scripts/run.py                                   # three tanks, nominal, staircase
python scripts/run.py experiment=vdv_noise_staircase
python scripts/run.py -m controller.horizon=3,5,8 case=nominal,noise

Every job of the command line is checked before the first one starts; a bad setting ends with
``error: <what is wrong>`` and exit status 2 (``--debug`` or HYDRA_FULL_ERROR=1 for the
traceback). Ctrl-C stops a run between two steps, saves it and prints the ``resume=`` command.
"""

from __future__ import annotations

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

import rknn_torch.app.schema  # noqa: F401  (registers the structured-config schema)
from rknn_torch.app.cli import check_run, main, record_failure
from rknn_torch.app.compose import CONFIG_PATH
from rknn_torch.app.runner import run


@hydra.main(version_base="1.3", config_path=CONFIG_PATH, config_name="config")
def job(cfg: DictConfig) -> float:
    hc = HydraConfig.get()
    out_dir = hc.runtime.output_dir
    metrics = None
    with record_failure(out_dir):  # a failed sweep job: error.txt, and the sweep goes on
        metrics = run(cfg, out_dir, overrides=list(hc.overrides.task))
    if metrics is None:
        return float("nan")
    # The return value is what Hydra's sweepers optimise: the worst output's ISE.
    return max(m["ise"]["mean"] for m in metrics["outputs"].values())


if __name__ == "__main__":
    main(job, "config", check_run)
