"""``di2 reproduce --backend ray [--address ADDR]``: the study's phases (:mod:`di2_trl.study.phases`) as
Ray tasks over one shared output directory.

- A phase is submitted once the phases it needs are recorded as done; Ray places it where its CPUs are free
  (``workers`` CPUs for collection, training and evaluation, 1 for combining and the report; ``train_cpus``
  for a training when given, its torch threads capped to them: for machines where one training does not use
  ``workers`` threads well; on the 2-core VM two 1-thread trainings make 0.95-0.98x the steps of one at 2
  threads, docs/TRAINING.md "Threads").
- A finished phase writes ``<out_dir>/phases/<name>.json`` atomically (its seconds and attempts); a rerun of
  the same command skips every recorded phase, and each phase itself resumes what an interrupted attempt left
  (collection, training and evaluation continue from their files).
- A failed phase is retried ``max_retries`` times by Ray; then the run cancels what is still running and
  stops with :class:`PhaseFailedError`, naming the phase, its attempts and its last error.
- Every node must see ``out_dir`` at the same path (a shared filesystem) and have the package installed
  (``pip install 'di2-trl[ray]'``); a relative ``out_dir`` is taken relative to the driver's directory,
  which must then exist on the nodes too.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from di2_trl.io import atomic_write_json, read_json
from di2_trl.study.config import ReproduceConfig, check_study_dir, seed_config
from di2_trl.study.phases import COMBINE, REPORT, TRAIN, Phase, run_phase, study_phases

RECORDS = "phases"
RECORD_FORMAT = "di2-phase/1"


class PhaseFailedError(RuntimeError):
    pass


def record_path(out_dir: str | Path, name: str) -> Path:
    return Path(out_dir) / RECORDS / f"{name}.json"


def attempts_path(out_dir: str | Path, name: str) -> Path:
    return Path(out_dir) / RECORDS / f"{name}.attempts.json"


def is_done(out_dir: str | Path, name: str) -> bool:
    path = record_path(out_dir, name)
    return path.is_file() and read_json(path, "phase record").get("format") == RECORD_FORMAT


def _attempts(out_dir: str | Path, name: str) -> dict[str, Any]:
    path = attempts_path(out_dir, name)
    return read_json(path, "phase attempts") if path.is_file() else {"attempts": 0, "errors": []}


def execute(cfg_dict: dict[str, Any], name: str, probe_budget: int, cwd: str, cpus: int = 0) -> float:
    """One attempt at phase ``name`` (a Ray task of ``cpus`` CPUs); records it done, with the torch threads it
    ran with (a thread count changes a training's float reduction order, hence its weights), and returns its
    seconds."""
    import torch

    if cpus:  # a Ray worker process may run tasks of other sizes in turn: each task sets its own cap
        os.environ["OMP_NUM_THREADS"] = str(cpus)
        torch.set_num_threads(cpus)
    cfg = ReproduceConfig.from_dict(cfg_dict, source=f"ray phase {name}")
    if not Path(cfg.out_dir).is_absolute():
        if not Path(cwd).is_dir():
            raise FileNotFoundError(f"phase {name!r}: out_dir {cfg.out_dir!r} is relative and the driver's directory "
                                    f"{cwd} does not exist on this node; give an absolute out_dir on a shared "
                                    "filesystem")
        os.chdir(cwd)
    phase = {p.name: p for p in study_phases(cfg, probe_budget)}[name]
    tries = _attempts(cfg.out_dir, name)
    tries["attempts"] += 1
    atomic_write_json(attempts_path(cfg.out_dir, name), tries)
    t0 = time.perf_counter()
    try:
        run_phase(cfg, phase)
    except BaseException as err:
        tries["errors"].append(f"{type(err).__name__}: {err}"[:2000])
        atomic_write_json(attempts_path(cfg.out_dir, name), tries)
        raise
    seconds = time.perf_counter() - t0
    atomic_write_json(record_path(cfg.out_dir, name), {
        "format": RECORD_FORMAT, "phase": name, "kind": phase.kind, "seconds": seconds, "cpus": cpus,
        "torch_threads": torch.get_num_threads(), "attempts": tries["attempts"],
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S"), "node": os.uname().nodename})
    return seconds


def import_ray() -> Any:
    try:
        import ray
    except ImportError as err:
        raise ModuleNotFoundError("--backend ray needs Ray: pip install 'di2-trl[ray]' (ray==2.60.0)") from err
    return ray


def connect(ray: Any, address: str | None, **init_kw: Any) -> bool:
    """Join the cluster at ``address`` (None: start a local instance); True when this call started Ray (the
    caller shuts it down). A Ray already initialised in this process is used as it is."""
    if ray.is_initialized():
        return False
    if address:
        check_reachable(address)
    try:
        ray.init(address=address or "local", include_dashboard=False, log_to_driver=False, **init_kw)
    except Exception as err:  # Ray raises ConnectionError, RuntimeError or its own errors here
        where = f"the Ray cluster at {address!r}" if address else "a local Ray instance"
        raise ConnectionError(f"cannot start or join {where}: {type(err).__name__}: {err}") from err
    return True


def check_reachable(address: str, timeout: float = 10.0) -> None:
    """A ``host:port`` (or ``ray://host:port``) that accepts no TCP connection is refused at once, naming it
    (Ray itself retries for minutes); ``auto`` and other forms are left to Ray."""
    import socket

    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not port.isdigit():
        return
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as err:
        raise ConnectionError(f"cannot reach the Ray cluster at {address!r}: {err} (start it with "
                              f"`ray start --head --port={port}`, or check the address)") from err


def _cpus(cfg: ReproduceConfig, phase: Phase, train_cpus: int | None = None) -> int:
    if phase.kind in (COMBINE, REPORT):
        return 1
    if train_cpus and phase.kind == TRAIN and "factor" not in phase.args:  # a budget probe also evaluates
        return train_cpus
    return max(1, cfg.workers)


def write_timing(cfg: ReproduceConfig, phases: list[Phase], wall_s: float, report: Phase | None = None) -> None:
    """``timing.json`` of a Ray study before its ``report`` phase: the seconds of the phases' tasks summed per
    group (they overlap on a cluster) and the driver's wall time summed over runs. A seed's report
    (``seed<k>/report``) gets its seed's ``timing.json``, from that seed's phases. A study begun by the local
    run keeps that run's figures as ``local`` and counts them in (the phases it finished are quick no-ops as
    Ray tasks): :func:`di2_trl.study.seeds_report.study_wall_s` is the whole study's time."""
    seed = (report.args.get("seed") if report is not None else None)
    if seed is None:
        mine, path, wall = [p for p in phases if "seed" not in p.args], Path(cfg.out_dir) / "timing.json", wall_s
    else:
        sub = seed_config(cfg, seed)
        mine, path, wall = [p for p in phases if p.args.get("seed") == seed], Path(sub.out_dir) / "timing.json", 0.0
    old = read_json(path, "timing") if path.is_file() else {}
    groups: dict[str, float] = {}
    for p in mine:
        if is_done(cfg.out_dir, p.name) and p.kind != REPORT:
            name = p.name.split("/", 1)[1] if seed is not None else p.name
            group = name.split("/", 1)[0].replace("analysis", "analyses")
            seconds = float(read_json(record_path(cfg.out_dir, p.name), "phase record")["seconds"])
            groups[group] = groups.get(group, 0.0) + seconds
    ray_old = old if old.get("backend") == "ray" else {}
    local = ray_old.get("local") if ray_old else (old or None)
    for group, seconds in (local or {}).get("phases", {}).items():
        groups[group] = groups.get(group, 0.0) + float(seconds)
    before = float(ray_old["total_s"]) if ray_old else float((local or {}).get("total_s", 0.0))
    total = before + wall if seed is None else sum(groups.values())
    atomic_write_json(path, {"backend": "ray", "phases": groups, "runs": int(ray_old.get("runs", 0)) + 1,
                             "total_s": total, **({"local": local} if local else {}),
                             "note": "phases: task seconds summed per group (parallel on a cluster); total_s: "
                                     + ("wall" if seed is None else "the seed's task seconds")
                                     + ("; local: the local run's figures before Ray continued it" if local else "")})


def run_ray(cfg: ReproduceConfig, *, address: str | None = None, probe_budget: int = 0, max_retries: int = 2,
            train_cpus: int | None = None, log: Callable[[str], None] = lambda s: None, **init_kw: Any) -> Path:
    """Run (or continue) the study with every phase a Ray task; returns the path of ``RESULTS.md``.
    ``train_cpus``: the CPUs (and torch threads) of each training phase (None: ``cfg.workers``).
    ``init_kw`` go to ``ray.init`` when this call starts Ray (e.g. ``num_cpus``)."""
    if max_retries < 0:
        raise ValueError(f"max_retries must be >= 0, got {max_retries}")
    if train_cpus is not None and train_cpus < 1:
        raise ValueError(f"train_cpus must be >= 1 (the CPUs of each training phase), got {train_cpus}")
    ray = import_ray()
    t0 = time.perf_counter()
    out = check_study_dir(cfg)
    phases = study_phases(cfg, probe_budget)
    done = {p.name for p in phases if is_done(out, p.name)}
    log(f"ray: {len(phases)} phases, {len(done)} already done (records in {out / RECORDS})")
    started = connect(ray, address, **init_kw)
    try:
        _schedule(ray, cfg, phases, done, probe_budget, max_retries, t0, log, train_cpus)
    finally:
        if started:
            ray.shutdown()
    return out / "RESULTS.md"


def _schedule(ray: Any, cfg: ReproduceConfig, phases: list[Phase], done: set[str], probe_budget: int,
              max_retries: int, t0: float, log: Callable[[str], None], train_cpus: int | None = None) -> None:
    remote = ray.remote(execute)
    cwd, cfg_dict = os.getcwd(), cfg.to_dict()
    waiting = [p for p in phases if p.name not in done]
    running: dict[Any, Phase] = {}
    while waiting or running:
        for p in [p for p in waiting if all(a in done for a in p.after)]:
            if p.kind == REPORT:
                write_timing(cfg, phases, time.perf_counter() - t0, p)
            attempts_path(cfg.out_dir, p.name).unlink(missing_ok=True)  # count this run's attempts only
            cpus = _cpus(cfg, p, train_cpus)
            ref = remote.options(num_cpus=cpus, max_retries=max_retries, retry_exceptions=True,
                                 name=p.name).remote(cfg_dict, p.name, probe_budget, cwd, cpus)
            running[ref] = p
            waiting.remove(p)
        if not running:
            raise RuntimeError(f"phases {[p.name for p in waiting]} wait for phases that never run")
        finished, _ = ray.wait(list(running), num_returns=1)
        for ref in finished:
            p = running.pop(ref)
            try:
                seconds = ray.get(ref)
            except Exception as err:
                for other in running:  # interrupted, they resume on the rerun
                    ray.cancel(other)
                if running:
                    ray.wait(list(running), num_returns=len(running), timeout=60)
                tries = _attempts(cfg.out_dir, p.name)
                last = tries["errors"][-1] if tries["errors"] else f"{type(err).__name__}: {err}"
                raise PhaseFailedError(
                    f"{cfg.out_dir}: phase {p.name!r} failed after {tries['attempts']} attempt(s) "
                    f"(max_retries={max_retries}): {last}\n{len(done)} phases are done and recorded in "
                    f"{Path(cfg.out_dir) / RECORDS}; fix the cause and rerun the same command to continue") from err
            done.add(p.name)
            log(f"ray: done {p.name} ({seconds:.0f} s) [{len(done)}/{len(phases)}]")
