"""Run a sweep's trials as Ray tasks, skipping the ones a previous run finished.

A trial is finished when its folder holds ``result.json`` (written atomically by the
driver as the task's result arrives, so a sweep killed mid-way keeps every finished
trial and a rerun starts only the others; an unfinished trial's folder is cleared and
run again). Local Ray by default (``num_cpus`` cores), a running cluster by
``address``; on a cluster the trial folders live on the worker's disk, the results
table on the driver's.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from aqr_field.atomic_io import write_atomic
from aqr_field.errors import ConfigError
from aqr_field.sweep.spec import SweepSpec, Trial
from aqr_field.sweep.trials import check_params, run_trial

__all__ = ["RESULT_FILE", "TrialResult", "run_sweep", "read_result"]

RESULT_FILE = "result.json"
# every trial is single-threaded: numpy/torch in a worker must not fan out over the cores
_THREAD_ENV = {k: "1" for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")}


@dataclass
class TrialResult:
    trial: Trial
    metrics: dict[str, float]
    seconds: float
    skipped: bool  # finished by an earlier run of the sweep


def read_result(folder: Path) -> dict[str, Any] | None:
    """A finished trial's result document, or None (absent or unreadable: not finished)."""
    try:
        doc = json.loads((folder / RESULT_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) and isinstance(doc.get("metrics"), dict) else None


def _timed_trial(kind: str, params: dict, folder: str, base_dir: str) -> tuple[dict, float]:
    t0 = time.perf_counter()
    metrics = run_trial(kind, params, folder, base_dir)
    return metrics, time.perf_counter() - t0


def run_sweep(
    spec: SweepSpec,
    out: str | Path,
    base_dir: str | Path,
    *,
    address: str | None = None,
    num_cpus: int = 1,
    on_result: Callable[[TrialResult], None] | None = None,
    run: bool = True,
) -> list[TrialResult]:
    """Every trial of ``spec`` finished under ``out/<trial id>/``; results in grid order.

    ``run=False`` starts nothing and returns the trials an earlier run finished.
    """
    out = Path(out)
    trials = spec.trials()
    for trial in trials:
        try:
            check_params(spec.kind, trial.params)
        except ConfigError as err:
            raise ConfigError(f"trial {trial.id}: {err}") from None
    # Ray is the optional [sweep] extra; only a sweep with trials to run loads it
    try:
        import ray
    except ImportError:
        raise ConfigError("aqr-fly sweep needs Ray: pip install 'aqr-field[sweep]'") from None
    out.mkdir(parents=True, exist_ok=True)
    done: dict[str, TrialResult] = {}
    todo = []
    for trial in trials:
        doc = read_result(out / trial.id)
        if doc is not None:
            done[trial.id] = TrialResult(trial, doc["metrics"], doc.get("seconds", 0.0), True)
            if on_result:
                on_result(done[trial.id])
        elif run:
            shutil.rmtree(out / trial.id, ignore_errors=True)
            todo.append(trial)
    if not run:
        return [done[t.id] for t in trials if t.id in done]
    if todo:
        started_here = not ray.is_initialized()
        if started_here:
            env = {"env_vars": dict(_THREAD_ENV)}
            if address:
                ray.init(address=address, runtime_env=env, log_to_driver=False)
            else:
                ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False,
                         runtime_env=env)
        try:
            # a worker killed under it (Ray's OOM killer on a shared machine) is retried;
            # a trial's own error is not
            task = ray.remote(num_cpus=spec.cpus_per_trial, max_retries=3)(_timed_trial)
            pending = {
                task.remote(spec.kind, t.params, str((out / t.id).resolve()),
                            str(Path(base_dir).resolve())): t
                for t in todo
            }
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                trial = pending.pop(ready[0])
                try:
                    metrics, seconds = ray.get(ready[0])
                except ray.exceptions.RayTaskError as err:
                    cause = err.as_instanceof_cause()
                    raise ConfigError(f"trial {trial.id} failed: {cause}".splitlines()[0]) from None
                except ray.exceptions.RayError as err:  # the worker died (OOM, node lost)
                    reason = str(err).splitlines()[0]
                    raise ConfigError(f"trial {trial.id}: its Ray worker died ({reason}); "
                                      "rerun the sweep to resume") from None
                doc = {"trial": trial.id, "labels": trial.labels, "params": trial.params,
                       "metrics": metrics, "seconds": round(seconds, 2)}
                (out / trial.id).mkdir(parents=True, exist_ok=True)
                write_atomic(out / trial.id / RESULT_FILE,
                             (json.dumps(doc, indent=2, default=str) + "\n").encode())
                done[trial.id] = TrialResult(trial, metrics, seconds, False)
                if on_result:
                    on_result(done[trial.id])
        finally:
            if started_here:
                ray.shutdown()
    return [done[t.id] for t in trials]

