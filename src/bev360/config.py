"""Where the Hydra config tree lives and how code outside ``@hydra.main`` composes it.

One ``compose_config`` serves the commands that compose configs themselves (``bench`` helpers, ``sweep``
trials) and the tests, so a composed config means the same everywhere: the real ``conf/`` tree, the
``hydra`` node included, and ``HydraConfig`` set so ``${hydra:...}`` interpolations resolve.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from omegaconf import DictConfig


def _shipped_dir(name: str) -> Path:
    """``conf`` / ``sweeps``: the repository's folder in a checkout (editable install), else the wheel's copy."""
    here = Path(__file__).resolve().parent
    checkout = here.parents[1] / name
    return checkout if checkout.is_dir() and (here.parent.name == "src") else here / name


#: The Hydra config tree: conf/ of the repository, or bev360/conf of an installed wheel.
CONFIG_DIR = _shipped_dir("conf")
#: Study specs and multirun configs: sweeps/ of the repository, or bev360/sweeps of an installed wheel.
SWEEPS_DIR = _shipped_dir("sweeps")


def compose_config(
    config_name: str = "train",
    overrides: Sequence[str] = (),
    *,
    run_dir: str | Path | None = None,
    job_num: int | None = None,
    config_dir: str | Path = CONFIG_DIR,
) -> DictConfig:
    """Compose ``<config_dir>/<config_name>.yaml`` with Hydra ``overrides`` outside ``@hydra.main``.

    ``run_dir`` becomes the run's output dir (``hydra.run.dir``, ``hydra.runtime.output_dir`` and
    ``paths.output_dir``), as a real run would set it; ``job_num`` sets ``hydra.job.num`` / ``hydra.job.id``
    (a multirun job's number). The config carries its ``hydra`` node and is registered with ``HydraConfig``,
    so ``${hydra:...}`` interpolations and ``HydraConfig.get()`` work afterwards.
    """
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.hydra_config import HydraConfig

    config_dir = Path(config_dir)
    if not (config_dir / f"{config_name}.yaml").is_file():
        raise FileNotFoundError(
            f"{config_dir / (config_name + '.yaml')} not found: compose_config reads the project's conf/ tree "
            "(reinstall bev360, or pass config_dir=)"
        )
    extra: list[str] = []
    if job_num is not None:
        extra += [f"hydra.job.num={job_num}", f"hydra.job.id={job_num}"]
    if run_dir is not None:
        out = str(Path(run_dir).resolve())
        extra += [f"hydra.run.dir={out}", f"hydra.runtime.output_dir={out}", f"paths.output_dir={out}"]
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(config_dir), version_base="1.3"):
        cfg = compose(config_name, overrides=[*overrides, *extra], return_hydra_config=True)
    HydraConfig.instance().set_config(cfg)
    return cfg
