"""Run a sweep's trials as Ray tasks or local processes, skipping the ones already finished.

A trial is finished when its folder holds ``result.json`` (written atomically by the
driver as the task's result arrives, so a sweep killed mid-way keeps every finished
trial and a rerun starts only the others; an unfinished trial's folder is cleared and
run again). Local Ray by default (``num_cpus`` cores), a running cluster by
``address``; on a cluster the trial folders live on the worker's disk, the results
table on the driver's. ``local=True`` runs the same trials in a pool of local processes
(``concurrent.futures``) instead of Ray: same folders, same ``result.json``, same resume.

Local Ray is given ``start_timeout_s`` to start (``RAY_START_TIMEOUT_S`` by default),
passed to the processes it starts through Ray's own knobs (``START_KNOBS``); a Ray that
does not start is one line naming that setting and ``--local``.

Every result records the code version its worker ran (``aqr_field.sweep.code_version``).
A finished trial whose sources differ from the driver's is stale: by default the sweep
refuses to go on (one line naming the trial and both versions, before anything runs);
``on_code_change="rerun"`` runs the stale trials again, ``"accept"`` keeps them.
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing
import os
import shutil
import socket
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from aqr_field.atomic_io import write_atomic
from aqr_field.errors import ConfigError
from aqr_field.sweep.code_version import code_version, describe
from aqr_field.sweep.spec import SweepSpec, Trial
from aqr_field.sweep.trials import check_params, run_trial

__all__ = ["CODE_CHANGE_CHOICES", "RAY_START_TIMEOUT_S", "RESULT_FILE", "START_KNOBS",
           "TrialResult", "run_sweep", "read_result"]

RESULT_FILE = "result.json"
CODE_CHANGE_CHOICES = ("refuse", "rerun", "accept")
# every trial is single-threaded: numpy/torch in a worker must not fan out over the cores
_THREAD_ENV = {k: "1" for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
# Ray's own defaults (30 s for the GCS, 60 s for a worker to register) are minutes short on
# a loaded laptop, where one `nice` sweep shares two cores with everything else
RAY_START_TIMEOUT_S = 600.0
# Ray's knobs (environment variables its processes read at start) that the timeout sets:
# the wait for the GCS's port (ray/_private/node.py), the wait for the node to register
# (RayConfig raylet_start_wait_time_s: earlier Rays' node.py read it, 2.32's among them;
# 2.61's is a fixed 30 s no setting reaches, so --local is the way round it there) and a
# worker process's registration with the raylet (RayConfig).
START_KNOBS = ("RAY_gcs_server_port_wait_time_s", "RAY_raylet_start_wait_time_s",
               "RAY_worker_register_timeout_seconds")


@dataclass
class TrialResult:
    trial: Trial
    metrics: dict[str, float]
    seconds: float
    skipped: bool  # finished by an earlier run of the sweep
    code: dict[str, Any] | None = None  # the code version it ran on (None: not recorded)


def read_result(folder: Path) -> dict[str, Any] | None:
    """A finished trial's result document, or None (absent or unreadable: not finished)."""
    try:
        doc = json.loads((folder / RESULT_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) and isinstance(doc.get("metrics"), dict) else None


def _timed_trial(kind: str, params: dict, folder: str,
                 base_dir: str) -> tuple[dict, float, dict]:
    t0 = time.perf_counter()
    metrics = run_trial(kind, params, folder, base_dir)
    return metrics, time.perf_counter() - t0, code_version()


def _check_address(address: str) -> None:
    """A HOST:PORT (or ray://HOST:PORT) nobody answers on is refused in seconds, not after
    Ray's own minutes of retrying; ``auto`` is left to Ray."""
    if address == "auto":
        return
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f"--address {address!r}: expected HOST:PORT, ray://HOST:PORT or auto")
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except OSError as err:
        raise ConfigError(f"--address {address}: no Ray cluster answers there "
                          f"({err.strerror or err})") from None


def _same_code(a: dict[str, Any] | None, b: dict[str, Any]) -> bool:
    return bool(a) and a.get("sources") == b["sources"]


@contextlib.contextmanager
def _environ(values: dict[str, str]) -> Iterator[None]:
    """``os.environ`` with ``values`` set, for the processes started inside; restored after."""
    before = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for key, value in before.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def _slots(num_cpus: int, cpus_per_trial: float) -> int:
    """Trials at a time: as many as Ray would schedule on ``num_cpus`` cores."""
    return max(1, int(num_cpus // cpus_per_trial))


_Job = tuple[Trial, tuple[str, dict, str, str]]
_Done = Iterator[tuple[Trial, tuple[dict, float, dict]]]


def _local_results(jobs: list[_Job], workers: int) -> _Done:
    """Each job's ``_timed_trial`` in a pool of local processes, as each one finishes."""
    # spawned, not forked: a fresh interpreter per worker (no copied threads or torch
    # state), its numpy/torch single-threaded by the environment it inherits
    context = multiprocessing.get_context("spawn")
    with _environ(_THREAD_ENV), ProcessPoolExecutor(workers, mp_context=context) as pool:
        pending = {pool.submit(_timed_trial, *args): trial for trial, args in jobs}
        try:
            for future in as_completed(pending):
                trial = pending[future]
                try:
                    yield trial, future.result()
                except BrokenProcessPool as err:  # a worker killed under it (OOM)
                    raise ConfigError(f"trial {trial.id}: its worker process died ({err}); "
                                      "rerun the sweep to resume") from None
                except Exception as err:  # as Ray's RayTaskError: any error of the trial's own
                    raise ConfigError(f"trial {trial.id} failed: {err}".splitlines()[0]) from None
        finally:
            for future in pending:
                future.cancel()


def _ray_results(jobs: list[_Job], cpus_per_trial: float, *, address: str | None,
                 num_cpus: int, start_timeout_s: float) -> _Done:
    """Each job's ``_timed_trial`` as a Ray task (local Ray or ``address``), as each finishes."""
    # Ray is the optional [sweep] extra; only a sweep with trials to run on it loads it
    try:
        import ray
    except ImportError:
        raise ConfigError("aqr-fly sweep needs Ray: pip install 'aqr-field[sweep]' "
                          "(or --local: the same trials in local processes)") from None
    started_here = not ray.is_initialized()
    if started_here:
        env = {"env_vars": dict(_THREAD_ENV)}
        if address:
            try:
                ray.init(address=address, runtime_env=env, log_to_driver=False)
            except (ConnectionError, ValueError, RuntimeError) as err:
                raise ConfigError(f"--address {address}: "
                                  f"{str(err).splitlines()[0]}") from None
        else:
            knobs = dict.fromkeys(START_KNOBS, str(int(start_timeout_s)))
            try:
                with _environ(knobs):
                    ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False,
                             runtime_env=env)
            except Exception as err:  # Ray's start-up failure is a bare Exception
                raise ConfigError(
                    f"local Ray did not start ({(str(err).splitlines() or [repr(err)])[0]}); "
                    f"ray_start_timeout_s (--ray-start-timeout) is {start_timeout_s:g} s: "
                    "raise it, or run the same trials without Ray: --local") from None
    try:
        # a worker killed under it (Ray's OOM killer on a shared machine) is retried;
        # a trial's own error is not
        task = ray.remote(num_cpus=cpus_per_trial, max_retries=3)(_timed_trial)
        pending = {task.remote(*args): trial for trial, args in jobs}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            trial = pending.pop(ready[0])
            try:
                result = ray.get(ready[0])
            except ray.exceptions.RayTaskError as err:
                cause = err.as_instanceof_cause()
                raise ConfigError(f"trial {trial.id} failed: {cause}".splitlines()[0]) from None
            except ray.exceptions.RayError as err:  # the worker died (OOM, node lost)
                reason = str(err).splitlines()[0]
                raise ConfigError(f"trial {trial.id}: its Ray worker died ({reason}); "
                                  "rerun the sweep to resume") from None
            yield trial, result
    finally:
        if started_here:
            ray.shutdown()


def run_sweep(
    spec: SweepSpec,
    out: str | Path,
    base_dir: str | Path,
    *,
    address: str | None = None,
    num_cpus: int = 1,
    on_result: Callable[[TrialResult], None] | None = None,
    on_note: Callable[[str], None] | None = None,
    run: bool = True,
    on_code_change: Literal["refuse", "rerun", "accept"] = "refuse",
    local: bool = False,
    start_timeout_s: float = RAY_START_TIMEOUT_S,
) -> list[TrialResult]:
    """Every trial of ``spec`` finished under ``out/<trial id>/``; results in grid order.

    ``local=True`` runs the trials in ``num_cpus / cpus_per_trial`` local processes, not
    on Ray; ``start_timeout_s`` is how long local Ray may take to start.

    ``run=False`` starts nothing and returns the trials an earlier run finished
    (stale ones only with ``on_code_change="accept"``). ``on_note`` gets one line per
    stale trial that is run again.
    """
    out = Path(out)
    trials = spec.trials()
    for trial in trials:
        try:
            check_params(spec.kind, trial.params)
        except ConfigError as err:
            raise ConfigError(f"trial {trial.id}: {err}") from None
    if local and address:
        raise ConfigError("--local runs the trials without Ray: it takes no --address")
    if not start_timeout_s > 0:
        raise ConfigError(f"ray_start_timeout_s: must be more than 0 s, got {start_timeout_s:g}")
    if address and run:
        _check_address(address)
    current = code_version()
    finished = {t.id: read_result(out / t.id) for t in trials}
    stale = [t for t in trials
             if finished[t.id] is not None and not _same_code(finished[t.id].get("code"), current)]
    if stale and (on_code_change == "refuse" or (on_code_change == "rerun" and not run)):
        first = stale[0]
        raise ConfigError(
            f"{out}: {len(stale)} finished trial(s) ran on other code (first {first.id}: "
            f"{describe(finished[first.id].get('code'))}; this is {describe(current)}); "
            "--code-changed rerun runs them again, --code-changed accept keeps them")
    if on_code_change == "rerun":
        for t in stale:
            if on_note:
                on_note(f"{t.id}: finished on {describe(finished[t.id].get('code'))}, "
                        "running it again on this code")
            finished[t.id] = None
    done: dict[str, TrialResult] = {}
    todo = []
    for trial in trials:
        doc = finished[trial.id]
        if doc is not None:
            done[trial.id] = TrialResult(trial, doc["metrics"], doc.get("seconds", 0.0), True,
                                         doc.get("code"))
            if on_result:
                on_result(done[trial.id])
        elif run:
            todo.append(trial)
    if not run:
        return [done[t.id] for t in trials if t.id in done]
    if todo:
        out.mkdir(parents=True, exist_ok=True)
        for trial in todo:  # an unfinished trial's folder starts over
            shutil.rmtree(out / trial.id, ignore_errors=True)
        jobs = [(trial, (spec.kind, trial.params, str((out / trial.id).resolve()),
                         str(Path(base_dir).resolve()))) for trial in todo]
        if local:
            finished_jobs = _local_results(jobs, _slots(num_cpus, spec.cpus_per_trial))
        else:
            finished_jobs = _ray_results(jobs, spec.cpus_per_trial, address=address,
                                         num_cpus=num_cpus, start_timeout_s=start_timeout_s)
        for trial, (metrics, seconds, code) in finished_jobs:
            doc = {"trial": trial.id, "labels": trial.labels, "params": trial.params,
                   "metrics": metrics, "seconds": round(seconds, 2), "code": code}
            (out / trial.id).mkdir(parents=True, exist_ok=True)
            write_atomic(out / trial.id / RESULT_FILE,
                         (json.dumps(doc, indent=2, default=str) + "\n").encode())
            done[trial.id] = TrialResult(trial, metrics, seconds, False, code)
            if on_result:
                on_result(done[trial.id])
    return [done[t.id] for t in trials]

