"""Writers of realistic run folders (metrics.json + a small BEV picture) and Optuna studies for the report tests."""

from __future__ import annotations

import json
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from bev360.record import RunRecord, write_record

#: (sampler, backbone, parameters in M, IoU_100 at the best γ, best γ): shaped like the paper's two models.
CONFIGS = (
    ("dense", "resnet101", 42.05, 0.40, 1.0),
    ("coarse_fine", "efficientnet_b4", 8.40, 0.33, 2.0),
)
GAMMAS = (0.0, 0.5, 1.0, 2.0, 5.0)
SEEDS = (0, 1)
#: Configuration fields of ``fake_metrics`` beyond sampler, backbone and parameters (a filled trial holds them too).
CONFIG_KEYS = ("loss", "experiment", "steps", "stage", "compat")


@dataclass
class FakeRuns:
    """What ``write_runs`` wrote: the valid metrics files, the bad ones (path → what is wrong) and the records."""

    root: Path
    valid: list[Path] = field(default_factory=list)
    bad: dict[Path, str] = field(default_factory=dict)
    metrics: list[dict] = field(default_factory=list)


def fake_metrics(
    sampler: str, backbone: str, params_m: float, peak: float, best_gamma: float, gamma: float, seed: int
) -> dict:
    """Plausible IoUs for one run: a parabola in γ around the configuration's best, a seed-dependent wobble."""
    rng = np.random.default_rng(zlib.crc32(f"{sampler}/{gamma}/{seed}".encode()))  # stable across processes
    iou_100 = peak - 0.012 * (gamma - best_gamma) ** 2 + rng.normal(0.0, 0.004)
    iou_100 = float(np.clip(iou_100, 0.05, 0.95))
    # Closer ranges score higher, as in the benchmark (near vehicles are larger in the fisheye image).
    return {
        "iou_100": iou_100,
        "iou_50": float(min(iou_100 + 0.11, 1.0)),
        "iou_20": float(min(iou_100 + 0.19, 1.0)),
        "params_m": params_m,
        "eff_score": 100.0 * iou_100 / params_m,
        "sampler": sampler,
        "backbone": backbone,
        "loss": "focal",
        "gamma": gamma,
        "seed": seed,
        "steps": 4000,
        "wall_time_s": 3600.0 + 10 * seed,
        "git_rev": "0123abc",
        "experiment": f"paper_{sampler}",
        "ckpt_path": None,
        "bev_picture": None,
        "stage": "val",
        "compat": "clean",
    }


def write_bev_png(path: Path, seed: int, size: int = 400) -> Path:
    """A BEV overlay picture: red prediction, green ground truth, yellow where both, on black."""
    rng = np.random.default_rng(seed)
    img = np.zeros((size, size, 3), np.uint8)
    for _ in range(8):
        r, c = rng.integers(20, size - 40, 2)
        h, w = rng.integers(8, 20, 2)
        cv2.rectangle(img, (int(c), int(r)), (int(c + w), int(r + h)), (0, 200, 0), -1)  # BGR green: GT
        dr, dc = rng.integers(-4, 5, 2)
        pred = np.zeros_like(img[..., 0])
        cv2.rectangle(pred, (int(c + dc), int(r + dr)), (int(c + dc + w), int(r + dr + h)), 255, -1)
        img[(pred > 0) & (img[..., 1] > 0)] = (0, 220, 255)  # yellow: true positive
        img[(pred > 0) & (img[..., 1] == 0)] = (0, 0, 230)  # red: false positive
    cv2.circle(img, (size // 2, size // 2), 3, (255, 255, 255), -1)  # ego car
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"could not write {path}")
    return path


def write_runs(
    root: Path,
    configs: tuple = CONFIGS,
    gammas: tuple = GAMMAS,
    seeds: tuple = SEEDS,
    bad: bool = True,
    pictures: int = 3,
    legacy: int = 1,
) -> FakeRuns:
    """Write Hydra-style multirun folders with one metrics.json each (and pictures for the first few); bad files too.

    The first ``legacy`` runs are written as before the record had a schema version (plain JSON, no version key),
    the others by ``bev360.record.write_record``, as train and eval write them now.
    """
    out = FakeRuns(Path(root))
    k = 0
    for sampler, backbone, params_m, peak, best_gamma in configs:
        for gamma in gammas:
            for seed in seeds:
                run = out.root / f"paper_{sampler}" / "multiruns" / "2026-12-01_10-00-00" / str(k)
                run.mkdir(parents=True, exist_ok=True)
                metrics = fake_metrics(sampler, backbone, params_m, peak, best_gamma, gamma, seed)
                metrics["run_dir"] = str(run)
                if k < pictures:
                    write_bev_png(run / "bev_val.png", seed=k)
                    # Relative and absolute forms both occur in practice.
                    metrics["bev_picture"] = "bev_val.png" if k % 2 else str(run / "bev_val.png")
                if k < legacy:
                    (run / "metrics.json").write_text(json.dumps(metrics, indent=2))
                else:
                    write_record(run / "metrics.json", RunRecord.from_dict(metrics))
                out.valid.append(run / "metrics.json")
                out.metrics.append(metrics)
                k += 1
    if bad:
        broken = out.root / "crashed" / "runs" / "a" / "metrics.json"
        broken.parent.mkdir(parents=True)
        broken.write_text('{"iou_100": 0.31, "iou_50": ')  # a run killed while writing
        out.bad[broken] = "malformed JSON"
        listed = out.root / "crashed" / "runs" / "b" / "metrics.json"
        listed.parent.mkdir(parents=True)
        listed.write_text("[0.31, 0.42, 0.5]")
        out.bad[listed] = "JSON list"
        percent = out.root / "crashed" / "runs" / "c" / "metrics.json"
        percent.parent.mkdir(parents=True)
        percent.write_text(json.dumps({"iou_100": 41.2, "iou_50": 52.0, "iou_20": 60.1, "gamma": 2.0}))
        out.bad[percent] = "iou_100"
    return out


def write_study(
    db: Path,
    name: str = "gamma",
    sampler: str = "coarse_fine",
    backbone: str = "efficientnet_b4",
    gammas: tuple = (0.25, 1.5, 3.0, 4.0),
    n_failed: int = 2,
    n_pruned: int = 1,
    storage: str | None = None,
    filled: bool = True,
) -> str:
    """An Optuna study like the sweep driver's (SQLite at ``db`` unless ``storage`` is given, e.g. ``journal:…``):
    COMPLETE trials with IoU user attrs, plus failed (the first with an error message) and pruned ones.

    ``filled``: the trials also hold the configuration fields of ``fake_metrics`` (loss, experiment, steps, stage,
    compat), as a trial does once its run's metrics.json is read; without, only what the sweeper stores."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    url = f"sqlite:///{db}" if storage is None else storage
    backend = url
    if url.startswith("journal:"):
        from optuna.storages.journal import JournalFileBackend

        backend = optuna.storages.JournalStorage(JournalFileBackend(url.removeprefix("journal:")))
    study = optuna.create_study(study_name=name, storage=backend, direction="maximize", load_if_exists=True)
    dist = {"model.loss.gamma": optuna.distributions.FloatDistribution(0.0, 5.0)}
    for i, gamma in enumerate(gammas):
        m = fake_metrics(sampler, backbone, 8.40, 0.33, 2.0, gamma, seed=100 + i)
        attrs = {k: m[k] for k in ("iou_100", "iou_50", "iou_20", "eff_score", "params_m")}
        attrs.update(sampler=sampler, backbone=backbone, run_dir=str(db.parent / f"trial_{i}"))
        if filled:
            attrs.update({k: m[k] for k in CONFIG_KEYS})
        study.add_trial(
            optuna.trial.create_trial(
                params={"model.loss.gamma": gamma}, distributions=dist, value=m["iou_100"], user_attrs=attrs
            )
        )
    for i in range(n_failed):
        attrs = {"error": f"RuntimeError: CUDA out of memory (trial {i})"} if i == 0 else {}
        study.add_trial(optuna.trial.create_trial(state=optuna.trial.TrialState.FAIL, user_attrs=attrs))
    for _ in range(n_pruned):
        study.add_trial(
            optuna.trial.create_trial(
                state=optuna.trial.TrialState.PRUNED,
                params={"model.loss.gamma": 4.5},
                distributions=dist,
                intermediate_values={0: 0.01},
            )
        )
    return url


def eval_of(train: dict, *, seed: int = 0, legacy: bool = False, **fields) -> dict:
    """The record ``python -m bev360.eval`` writes for the last checkpoint of the run ``train`` recorded: the same
    configuration, its training seed as ``train_seed``, its own ``seed``; ``legacy``: as version 1 wrote it (no
    ``kind``, no ``evaluated_ckpt``)."""
    run_dir = Path(str(train.get("run_dir") or "run"))
    record = dict(train, task_name="eval", seed=seed, train_seed=train.get("seed"), stage="test")
    record.update(iou_100=train["iou_100"] * 0.97, run_dir=str(run_dir.parent / f"eval_{run_dir.name}"))
    record.update(checkpoint=str(run_dir / "checkpoints" / "last.ckpt"), ckpt_path=str(run_dir / "last.ckpt"))
    if legacy:
        record.pop("kind", None)
    else:
        record.update(kind="eval", evaluated_ckpt=record["checkpoint"])
    record.update(fields)
    return record


#: Malformed metrics.json texts that once crashed a report, by what is wrong: (file text, words of the reason).
MALFORMED = {
    "nested 10^5 deep": (
        '{"iou_100": 0.3, "note": ' + "[" * 100_000 + "]" * 100_000 + "}",
        "nested too deep",
    ),
    "lone surrogate in a name": ('{"iou_100": 0.3, "sampler": "dense\\ud800"}', "unpaired surrogate"),
    "lone surrogate in a key": ('{"iou_100": 0.3, "\\udc80x": 1}', "unpaired surrogate"),
    "list where a dict belongs": ('{"iou_100": 0.3, "val": [0.3, 0.4]}', "`val` must be an object"),
    "integer past any float": ('{"iou_100": 1' + "0" * 400 + "}", "`iou_100` must be a finite number"),
}


def write_malformed(root: Path) -> dict[Path, str]:
    """One run folder per :data:`MALFORMED` case under ``root``; returns file → words its skip reason holds."""
    out = {}
    for i, (text, words) in enumerate(MALFORMED.values()):
        path = Path(root) / "malformed" / str(i) / "metrics.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")
        out[path] = words
    return out
