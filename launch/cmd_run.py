"""``kth run``: the distributed runtime, one OS process per learner plus the env server, over Zenoh.

The launcher validates the configuration (a bind test of ``--listen``, a free loopback port by
default, so that a port in use fails before any child starts), then starts ``python -m
env_server --listen`` as the run's router (a Zenoh peer) and one ``python -m agent_node
--connect`` per agent as its clients (subprocesses, never ``fork`` of a process with an open
session), and follows the run as one more client. It shows progress from the env server's per-episode messages, stops every child as
soon as one dies (or on Ctrl-C) and exits non-zero naming it. On success it writes
``summary.json``, ``episodes.npz`` (per-episode outcomes and transfer messages, comparable with
``SweepEngine``) and ``metrics.parquet`` (the per-block metrics of ``kth sweep``).

Run directory::

    summary.json        success rates, transfer messages by kind, deliveries, rejected messages,
                        advice timeouts, env-steps/s, wall time, peak RSS per process, config, versions
    episodes.npz        outcomes (E, n), steps, agent_steps, messages (E, 3), messages_per_agent (n, E, 3)
    metrics.parquet     per-block rows (launch/metrics.py SCHEMA), as kth sweep writes
    env_results.json    the env server's results, with every agent's report
    agent_<i>.json      each agent's own report
    processes.json      name, pid and command of every child
    logs/<name>.log     each child's log
    record/<name>.mcap  every message each child sent and received (protocol/recording.py; off with --no-record)
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from agent_node.accounting import TRANSFER_KINDS, receivers
from agent_node.transfer import TransferConfig
from agent_node.methods import METHOD_NAMES, make_method
from env_server.mnt_core import SCENARIOS, Outcome, scenario_config
from protocol import messages as m
from protocol.counters import cpu_s, peak_rss_kib
from protocol.keys import Keys, agent_name, check_run_id
from protocol.run_files import ENV_PROCESS, checkpoint_files, latest_complete, write_json
from protocol.versions import versions
from protocol.session import (Inbox, SessionError, check_can_listen, check_endpoint, default_listen, load_config_file,
                              open_session)

_ROOT = Path(__file__).resolve().parent.parent
EXIT_FAILED, EXIT_CONFIG, EXIT_INTERRUPTED = 1, 2, 130
RUN_CONFIG = "run_config.json"  # written before any child starts; what --resume reads


class ConfigError(ValueError):
    """A configuration that must fail before any child starts."""


@dataclass
class RunConfig:
    scenario: str
    method: str
    episodes: int
    seed: int
    out: Path
    switch_episode: int | None = None
    run_id: str | None = None
    listen: str | None = None
    force: bool = False
    query_timeout: float = 10.0
    step_timeout: float = 120.0
    block: int = 100
    progress: bool = True
    progress_timeout: float = 600.0  # seconds without a finished episode before the run is declared stalled
    record: bool = True  # every child records its messages to record/<name>.mcap
    checkpoint_every: int | None = None  # every node writes its state to checkpoints/ after every K-th episode
    listen_auto: bool = False  # --listen was not given: a resumed run takes a new free port
    resume_episode: int = 0  # this invocation starts at this episode, from checkpoints/ (kth run --resume)
    env_overrides: dict = field(default_factory=dict)  # MNTConfig fields over the scenario's (as kth sweep)
    learner: dict = field(default_factory=dict)  # LearnerConfig fields (as kth sweep)
    transfer: dict = field(default_factory=dict)  # TransferConfig fields (as kth sweep)
    zenoh_config: str | None = None  # a user Zenoh config file for the router and every child (docs/security.md)
    #: extra arguments per child name, for tests and experiments (e.g. {"agent_1": ["--step-timeout", "5"]})
    extra_args: dict[str, list[str]] = field(default_factory=dict)

    def validate(self) -> None:
        """Raise :class:`ConfigError` for anything that would make a child fail at start."""
        try:
            scenario_config(self.scenario, **self.env_overrides)
            TransferConfig(**self.transfer)
            if self.learner:  # (importing the learner imports torch: only when there is something to check)
                from agent_node.learner import LearnerConfig

                LearnerConfig(**self.learner)
        except (TypeError, ValueError) as exc:
            raise ConfigError(str(exc)) from None
        if self.episodes < 1:
            raise ConfigError(f"--episodes must be >= 1, got {self.episodes}")
        try:
            method = make_method(self.method, self.episodes, self.switch_episode)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        self.switch_episode = method.switch_episode
        if self.run_id is None:
            self.run_id = f"{self.scenario}-{self.method}-s{self.seed}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
        try:
            check_run_id(self.run_id)
            if self.listen is None:
                self.listen, self.listen_auto = default_listen(), True
            check_endpoint(self.listen)
            check_can_listen(self.listen)
            if self.zenoh_config is not None:
                load_config_file(self.zenoh_config)
        except (ValueError, SessionError) as exc:
            raise ConfigError(str(exc)) from None
        if self.block < 1:
            raise ConfigError(f"--block must be >= 1, got {self.block}")
        if self.checkpoint_every is not None and self.checkpoint_every < 1:
            raise ConfigError(f"--checkpoint-every must be >= 1, got {self.checkpoint_every}")
        for name in ("query_timeout", "step_timeout", "progress_timeout"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"--{name.replace('_', '-')} must be > 0")
        out = Path(self.out)
        if out.exists() and not out.is_dir():
            raise ConfigError(f"--out {out} exists and is not a directory")
        if not (self.force or self.resume_episode) and any(
                (out / f).exists() for f in ("summary.json", "env_results.json", "processes.json", RUN_CONFIG)):
            raise ConfigError(f"--out {out} holds a previous run; use --force to overwrite it or --resume {out} "
                              "to go on from its last checkpoint")

    def to_json(self) -> dict:
        """The configuration as JSON (what ``run_config.json`` holds and ``--resume`` reads)."""
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(self).items()}

    @classmethod
    def resume(cls, out: Path) -> "RunConfig":
        """The configuration of the run in ``out``, set to start at its last complete checkpoint."""
        out = Path(out)
        try:
            saved = json.loads((out / RUN_CONFIG).read_text())
        except (OSError, ValueError) as exc:
            raise ConfigError(f"--resume {out}: no readable {RUN_CONFIG} ({exc})") from None
        try:
            done = json.loads((out / "summary.json").read_text()).get("ok")
        except (OSError, ValueError):
            done = False
        if done:
            raise ConfigError(f"--resume {out}: the run is complete (summary.json says ok)")
        try:
            cfg = cls(**{k: v for k, v in saved.items() if k in cls.__dataclass_fields__})
        except TypeError as exc:
            raise ConfigError(f"--resume {out}: {RUN_CONFIG} does not hold a run configuration ({exc})") from None
        cfg.out = out
        if cfg.checkpoint_every is None:
            raise ConfigError(f"--resume {out}: the run was started without --checkpoint-every; nothing to resume")
        episode = latest_complete(out / "checkpoints", checkpoint_files(map(agent_name, range(cfg.n_agents))))
        if episode is None:
            raise ConfigError(f"--resume {out}: no complete checkpoint in {out / 'checkpoints'} (one is written after "
                              f"every {cfg.checkpoint_every} episodes)")
        cfg.resume_episode = episode
        if cfg.listen_auto:
            cfg.listen = None
        return cfg

    @property
    def connect(self) -> str:
        """The endpoint children connect to (a wildcard listen address is reached on loopback)."""
        proto, rest = self.listen.split("/", 1)
        host, port = rest.rsplit(":", 1)
        if host in ("0.0.0.0", "[::]"):
            host = "127.0.0.1"
        return f"{proto}/{host}:{port}"

    @property
    def n_agents(self) -> int:
        return scenario_config(self.scenario, **self.env_overrides).n_agents


@dataclass
class Child:
    name: str
    cmd: list[str]
    log_path: Path
    proc: subprocess.Popen | None = None

    @property
    def code(self) -> int | None:
        return self.proc.poll() if self.proc is not None else None


def _describe_exit(code: int) -> str:
    if code < 0:
        try:
            return f"was killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"was killed by signal {-code}"
    return f"exited with code {code}"


def _tail(path: Path, lines: int = 8) -> str:
    try:
        text = path.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    return "\n".join("    " + line for line in text[-lines:])


class Launcher:
    """Starts, watches and stops the processes of one run."""

    def __init__(self, cfg: RunConfig) -> None:
        self.cfg = cfg
        self.out = Path(cfg.out)
        self.children: list[Child] = []
        self.progress: list[m.Progress] = []
        self._progress_cpu: list[float] = []
        self._launcher_cpu: float | None = None
        self.rejected: Counter[str] = Counter()  # malformed ctl/progress messages
        self._detected_at: float | None = None
        self.t0 = time.perf_counter()

    def _commands(self) -> list[Child]:
        cfg = self.cfg
        py = [sys.executable, "-m"]
        common = ["--scenario", cfg.scenario, "--episodes", str(cfg.episodes), "--seed", str(cfg.seed),
                  "--run-id", cfg.run_id, "--out", str(self.out)]
        logs = self.out / "logs"
        rec = (lambda name: ["--record", str(self.out / "record" / f"{name}.mcap")]) if cfg.record else (lambda name: [])
        if cfg.env_overrides:
            common += ["--env-overrides", json.dumps(cfg.env_overrides)]
        if cfg.zenoh_config is not None:
            common += ["--zenoh-config", cfg.zenoh_config]
        if cfg.checkpoint_every is not None:
            common += ["--checkpoint-every", str(cfg.checkpoint_every), "--checkpoint-dir", str(self.out / "checkpoints"),
                       "--resume-episode", str(cfg.resume_episode)]
        children = [Child(ENV_PROCESS, py + ["env_server", "--listen", cfg.listen] + common + rec(ENV_PROCESS)
                          + cfg.extra_args.get(ENV_PROCESS, []), logs / f"{ENV_PROCESS}.log")]
        for i in range(cfg.n_agents):
            name = agent_name(i)
            cmd = py + ["agent_node", "--agent", str(i), "--method", cfg.method, "--connect", cfg.connect] + common
            cmd += [a for k in ("learner", "transfer") if getattr(cfg, k) for a in (f"--{k}", json.dumps(getattr(cfg, k)))]
            if cfg.switch_episode is not None:
                cmd += ["--switch-episode", str(cfg.switch_episode)]
            cmd += ["--query-timeout", str(cfg.query_timeout), "--step-timeout", str(cfg.step_timeout)] + rec(name)
            children.append(Child(name, cmd + cfg.extra_args.get(name, []), logs / f"{name}.log"))
        return children

    def _child_env(self) -> dict[str, str]:
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(_ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
        env.setdefault("OMP_NUM_THREADS", "1")
        env.setdefault("MKL_NUM_THREADS", "1")
        env["PYTHONUNBUFFERED"] = "1"
        return env

    # ------------------------------------------------------------------ run
    def run(self) -> int:
        cfg = self.cfg
        mnt = scenario_config(cfg.scenario, **cfg.env_overrides)
        self._prepare_dir()
        self.children = self._commands()
        env = self._child_env()
        inbox = Inbox()
        session = sub = None
        try:
            for c in self.children:
                log = open(c.log_path, "ab")  # a resumed run goes on in the same logs
                c.proc = subprocess.Popen(c.cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                          env=env, cwd=os.getcwd(), start_new_session=True)
                log.close()
            (self.out / "processes.json").write_text(json.dumps(
                [{"name": c.name, "pid": c.proc.pid, "cmd": shlex.join(c.cmd), "log": str(c.log_path)}
                 for c in self.children], indent=2) + "\n")
            start = f", resumed at episode {cfg.resume_episode}" if cfg.resume_episode else ""
            print(f"kth run {cfg.run_id}: {mnt.name}, {cfg.method}, {cfg.episodes} episodes, seed {cfg.seed}{start}; "
                  f"the env server is the router on {cfg.listen}; {len(self.children)} processes; logs in "
                  f"{self.out / 'logs'}", file=sys.stderr)
            session, failure = self._connect()
            if session is not None:
                with session:
                    sub = inbox.subscribe(session, Keys(cfg.run_id).progress, "progress")
                    try:
                        failure = self._watch(inbox, ctx=m.Context.of(mnt))
                    finally:
                        sub.undeclare()
        except KeyboardInterrupt:
            self._detected_at = time.time()
            self._stop_all()
            print("kth run: interrupted; stopped " + ", ".join(c.name for c in self.children), file=sys.stderr)
            self._write_failure("interrupted (Ctrl-C or SIGTERM)", None)
            return EXIT_INTERRUPTED
        if failure is not None:
            reason, culprit = failure
            self._detected_at = time.time()
            self._stop_all()
            print(f"kth run: {reason}", file=sys.stderr)
            self._write_failure(reason, culprit)
            return EXIT_FAILED
        wall = time.perf_counter() - self.t0
        try:
            summary = self._summarize(wall)
        except (OSError, KeyError, ValueError) as exc:
            print(f"kth run: the run finished but its results are incomplete: {exc}", file=sys.stderr)
            return EXIT_FAILED
        s = summary
        print(f"kth run: done in {wall:.1f} s: success {s['success_rate']:.3f}, "
              f"{s['env_steps_per_s']:.0f} env-steps/s, transfer messages "
              + ", ".join(f"{k} {v}" for k, v in s["transfer_messages"].items())
              + f"; advice timeouts {s['advice_timeouts']}; {self.out / 'summary.json'}", file=sys.stderr)
        return 0

    def _connect(self, timeout: float = 60.0):
        """A client session to the env server's router, retried while it starts: (session, None), or (None, why)
        when the env server dies first or does not listen within ``timeout`` seconds."""
        env_child, cfg = self.children[0], self.cfg
        deadline = time.monotonic() + timeout
        while True:
            if env_child.code is not None:
                return None, (self._failure_text(env_child, [env_child]), env_child.name)
            try:
                return open_session("client", connect=[cfg.connect], config_file=cfg.zenoh_config), None
            except SessionError as exc:
                if time.monotonic() > deadline:
                    return None, (f"the env server (pid {env_child.proc.pid}) did not listen on {cfg.listen} within "
                                  f"{timeout:g} s: {exc}; log {env_child.log_path}:\n{_tail(env_child.log_path)}",
                                  env_child.name)
                time.sleep(0.1)

    def _prepare_dir(self) -> None:
        """Clear the results of an earlier attempt; on resume keep its record as ``record.part<k>/`` (its
        episodes after the checkpoint are played again) and go on in the same logs."""
        cfg, out = self.cfg, self.out
        out.mkdir(parents=True, exist_ok=True)
        for stale in ("summary.json", "env_results.json", "episodes.npz", "metrics.parquet"):
            (out / stale).unlink(missing_ok=True)
        (out / "logs").mkdir(exist_ok=True)
        record = out / "record"
        if cfg.resume_episode and record.is_dir() and any(record.iterdir()):
            k = 1
            while (out / f"record.part{k}").exists():
                k += 1
            record.rename(out / f"record.part{k}")
        for stale in record.glob("*.mcap"):
            stale.unlink()
        if cfg.record:
            record.mkdir(exist_ok=True)
        if not cfg.resume_episode:
            for stale in (out / "logs").glob("*.log"):
                stale.unlink()
        write_json(out / RUN_CONFIG, cfg.to_json() | {"versions": versions()})

    def _write_failure(self, reason: str, culprit: str | None) -> None:
        """``summary.json`` of a run that did not finish: what happened, how far it got, how to go on."""
        cfg = self.cfg
        files = checkpoint_files(map(agent_name, range(cfg.n_agents)))
        ckpt = latest_complete(self.out / "checkpoints", files) if cfg.checkpoint_every is not None else None
        done = self.progress[-1].episode + 1 if self.progress else cfg.resume_episode
        summary = {
            "ok": False,
            "runtime": "kth run",
            "run_id": cfg.run_id,
            "failure": reason,
            "failed_process": culprit,
            "detected_at": self._detected_at,  # Unix time the launcher saw the failure (before stopping the others)
            "stopped_at": time.time(),
            "exit_codes": {c.name: c.code for c in self.children},
            "episodes": cfg.episodes,
            "episodes_done": done,
            "resumed_at_episode": cfg.resume_episode,
            "checkpoint_episodes": ckpt,
            "resume": f"kth run --resume {self.out}" if ckpt else None,
            "wall_s": time.perf_counter() - self.t0,
            "logs": str(self.out / "logs"),
            "record": str(self.out / "record") if cfg.record else None,
            "config": cfg.to_json(),
            "versions": versions(),
        }
        write_json(self.out / "summary.json", summary)
        hint = f"; go on with: kth run --resume {self.out}" if ckpt else ""
        print(f"kth run: {done} of {cfg.episodes} episodes done; {self.out / 'summary.json'}{hint}", file=sys.stderr)

    def _watch(self, inbox: Inbox, ctx: m.Context) -> tuple[str, str | None] | None:
        """Wait for the env server to finish; if any child dies first, why and which one (None: a stall)."""
        cfg = self.cfg
        bar = _Progress(cfg.episodes, cfg.progress, cfg.resume_episode)
        env_child = self.children[0]
        last_progress = time.monotonic()
        try:
            while True:
                item = inbox.get(0.1)
                if time.monotonic() - last_progress > cfg.progress_timeout:
                    return (f"no episode finished within {cfg.progress_timeout:g} s; the env server "
                            f"(pid {env_child.proc.pid}) seems stalled; log {env_child.log_path}:\n{_tail(env_child.log_path)}",
                            None)
                while item is not None:
                    try:
                        msg = m.decode(item[2], ctx, m.Progress)
                        last_progress = time.monotonic()
                        self.progress.append(msg)
                        self._progress_cpu.append(cpu_s())
                        bar.update(msg)
                    except m.MessageError:
                        self.rejected["progress"] += 1
                    if len(self.progress) >= 2 and self.progress[-1].env_steps > self.progress[0].env_steps:
                        self._launcher_cpu = 1000.0 * (self._progress_cpu[-1] - self._progress_cpu[0]) / (
                            self.progress[-1].env_steps - self.progress[0].env_steps)
                    item = inbox.get(0) if not inbox.q.empty() else None
                dead = [c for c in self.children if c.code is not None and (c.code != 0 or c is env_child)]
                if not dead:
                    continue
                if dead == [env_child] and env_child.code == 0:
                    return self._wait_agents()
                first = self._first_failed(dead)
                return self._failure_text(first, dead), first.name
        finally:
            bar.close()

    def _first_failed(self, dead: list[Child]) -> Child:
        """The child that failed first: one killed by a signal or failing on its own comes before the env
        server aborting because of it (exit 3) and agents stopped by the env server (exit 4)."""
        env_child = self.children[0]

        def rank(c: Child) -> int:
            if c.code < 0:
                return 0
            if c is env_child:
                return 2 if c.code == 3 else 1
            return 3 if c.code == 4 else 1

        return min(dead, key=rank)

    @staticmethod
    def _failure_text(first: Child, dead: list[Child]) -> str:
        others = [c for c in dead if c is not first]
        text = f"{first.name} (pid {first.proc.pid}) {_describe_exit(first.code)}; log {first.log_path}:\n{_tail(first.log_path)}"
        if others:
            text += "\n  also " + ", ".join(f"{c.name} {_describe_exit(c.code)}" for c in others)
        return text

    def _wait_agents(self) -> tuple[str, str] | None:
        deadline = time.monotonic() + 30.0
        for c in self.children[1:]:
            try:
                code = c.proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                return f"{c.name} (pid {c.proc.pid}) did not exit within 30 s of the run's end; log {c.log_path}", c.name
            if code != 0:
                return (f"{c.name} (pid {c.proc.pid}) {_describe_exit(code)}; log {c.log_path}:\n{_tail(c.log_path)}",
                        c.name)
        return None

    def _stop_all(self) -> None:
        """SIGTERM every child still running (its own process group), then SIGKILL after a grace period."""
        alive = [c for c in self.children if c.proc is not None and c.proc.poll() is None]
        for c in alive:
            try:
                os.killpg(c.proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + 5.0
        for c in alive:
            try:
                c.proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(c.proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                try:
                    c.proc.wait(10.0)
                except subprocess.TimeoutExpired:  # stuck in the kernel (e.g. a hung disk): report, do not hang
                    print(f"kth run: {c.name} (pid {c.proc.pid}) did not die within 10 s of SIGKILL", file=sys.stderr)

    # -------------------------------------------------------------- results
    def _summarize(self, wall: float) -> dict:
        cfg, out = self.cfg, self.out
        res = json.loads((out / "env_results.json").read_text())
        ep = np.load(out / "episodes.npz")
        outcomes, messages = ep["outcomes"], ep["messages"]
        n, n_ep = cfg.n_agents, len(outcomes)
        if n_ep != cfg.episodes or len(res["agents"]) != n:
            raise ValueError(f"{n_ep} of {cfg.episodes} episodes, {len(res['agents'])} of {n} agent reports")
        agents = res["agents"]
        sent = {k: int(messages[:, i].sum()) for i, k in enumerate(TRANSFER_KINDS)}
        final = max(1, int(round(n_ep * 0.1)))
        rejected: dict[str, int] = dict(res["rejected_messages"])
        for rep in [*agents.values(), {"rejected": self.rejected}]:
            for k, v in rep["rejected"].items():
                rejected[k] = rejected.get(k, 0) + v
        rate = lambda o, rows=slice(None): float((outcomes[rows] == o).mean())  # noqa: E731
        summary = {
            "ok": True,
            "runtime": "kth run",
            "run_id": cfg.run_id,
            "scenario": res["scenario"],
            "method": cfg.method,
            "switch_episode": cfg.switch_episode,
            "n_agents": n,
            "episodes": n_ep,
            "resumed_at_episode": cfg.resume_episode,
            "seed": cfg.seed,
            "success_rate": rate(Outcome.TARGET),
            "final_success_rate": rate(Outcome.TARGET, slice(n_ep - final, None)),
            "mine_rate": rate(Outcome.MINE),
            "collision_rate": rate(Outcome.COLLISION),
            "timeout_rate": rate(Outcome.TIMEOUT),
            "transfer_messages": sent,
            "transfer_messages_total": sum(sent.values()),
            "transfer_messages_per_episode": {k: v / n_ep for k, v in sent.items()},
            "deliveries": int(sum(v * receivers(k, n) for k, v in sent.items())),
            "deliveries_by_kind": {k: v * receivers(k, n) for k, v in sent.items()},
            "received_messages": {k: sum(a["received"][k] for a in agents.values()) for k in TRANSFER_KINDS},
            "rejected_messages": rejected,
            "rejected_messages_by_node": {"launcher": dict(self.rejected), "env_server": res["rejected_messages"]}
            | {name: a["rejected"] for name, a in agents.items()},
            "advice_timeouts": sum(a["advice_timeouts"] for a in agents.values()),
            "late_replies": sum(a["late_replies"] for a in agents.values()),
            "environment_messages": {"env_server": res["env_messages"]}
            | {name: a["env_messages"] for name, a in agents.items()},
            "env_steps": res["env_steps"],
            "agent_steps": res["agent_steps"],
            "env_steps_per_s": res["env_steps_per_s"],
            "loop_s": res["loop_s"],
            "startup_s": res["startup_s"],
            "wall_s": wall,
            "learner_s": {name: a["learner_s"] for name, a in agents.items()},
            "loop_cpu_s": {"env_server": res["cpu_s"]} | {name: a["cpu_s"] for name, a in agents.items()},
            "cpu_ms_per_env_step": self._cpu_per_step(res, agents),
            "advice_timings_ms": {name: a["timings"] for name, a in agents.items() if a["timings"]},
            "peak_rss_mib": {"launcher": peak_rss_kib() / 1024, "env_server": res["peak_rss_kib"] / 1024}
            | {name: a["peak_rss_kib"] / 1024 for name, a in agents.items()},
            "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items() if k != "extra_args"},
            "processes": [{"name": c.name, "pid": c.proc.pid, "cmd": shlex.join(c.cmd)} for c in self.children],
            "record": str(out / "record") if cfg.record else None,
            "versions": versions(),
        }
        write_json(out / "summary.json", summary)
        self._write_metrics(outcomes, messages, ep["agent_steps"])
        return summary

    def _cpu_per_step(self, res: dict, agents: dict) -> dict:
        """CPU milliseconds per env step during the episodes: every node's (the env server's includes the
        router's work), and this launcher's, measured between the first and the last progress message."""
        steps = max(res["env_steps"], 1)
        out = {"env_server": 1000.0 * res["cpu_s"] / steps}
        out |= {name: 1000.0 * a["cpu_s"] / steps for name, a in agents.items()}
        if self._launcher_cpu is not None:
            out["launcher"] = self._launcher_cpu
        out["total"] = sum(out.values())
        return out

    def _write_metrics(self, outcomes: np.ndarray, messages: np.ndarray, agent_steps: np.ndarray) -> None:
        """``metrics.parquet`` with the columns of ``kth sweep`` (one seed)."""
        try:
            from launch import metrics
        except ImportError:  # the sweep's metrics module is not there: episodes.npz still holds everything
            return
        cfg, n = self.cfg, self.cfg.n_agents
        tables = []
        for block, e0 in enumerate(range(0, len(outcomes), cfg.block)):
            e1 = min(e0 + cfg.block, len(outcomes))
            msg = messages[e0:e1][None]
            deliveries = (msg * np.array([receivers(k, n) for k in TRANSFER_KINDS])).sum(-1)
            tables.append(metrics.block_table(cfg.method, np.array([cfg.seed]), block, e0, outcomes[e0:e1][None],
                                              msg, deliveries, agent_steps[e0:e1][None]))
        metrics.write_parquet(tables, self.out / "metrics.parquet")


class _Progress:
    """A tqdm bar on a terminal, a line per 10 % of the episodes otherwise."""

    def __init__(self, total: int, enabled: bool, initial: int = 0) -> None:
        self.total, self.enabled = total, enabled
        self.bar = None
        self.done = initial
        self.success: list[float] = []
        self._next_line = (initial * 10 // total + 1) / 10
        if enabled and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, unit="ep", desc="kth run", dynamic_ncols=True)

    def update(self, p: m.Progress) -> None:
        self.done = p.episode + 1
        self.success.append(float((p.outcomes == Outcome.TARGET).mean()))
        recent = float(np.mean(self.success[-100:]))
        if self.bar is not None:
            self.bar.update(self.done - self.bar.n)
            self.bar.set_postfix(success=f"{recent:.2f}", steps_s=f"{p.env_steps / max(p.elapsed_s, 1e-9):.0f}")
        elif self.enabled and self.done >= self._next_line * self.total:
            print(f"kth run: episode {self.done}/{self.total}, success (last 100) {recent:.2f}", file=sys.stderr)
            while self._next_line * self.total <= self.done:
                self._next_line += 0.1

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``kth run``."""
    from launch.cmd_sweep import add_learner_options

    p = subparsers.add_parser(
        "run", help="one process per learner + the env server, over Zenoh (the distributed runtime)",
        description="Start the env server and one agent process per learner on this machine; the env server is the "
                    "run's Zenoh router on --listen, the agents its clients. Writes summary.json, episodes.npz and "
                    "metrics.parquet to --out. Stops everything and exits non-zero when any process dies.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--scenario", default="3a5m", help=f"one of {', '.join(SCENARIOS)}")
    p.add_argument("--method", default="kt-hybrid", help=f"one of {', '.join(METHOD_NAMES)}")
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--switch-episode", type=int, default=None,
                   help="KT-Hybrid's E, the first Boosting episode (default: 10%% of --episodes)")
    p.add_argument("--run-id", default=None, help="key namespace kth/<run-id>/ (default: from the config and time)")
    p.add_argument("--listen", default=None, metavar="ENDPOINT",
                   help="the env server's (the router's) endpoint (default: tcp/127.0.0.1:<a free port>)")
    p.add_argument("--out", type=Path, default=None, help="run directory (required unless --resume)")
    p.add_argument("--force", action="store_true", help="overwrite a previous run in --out")
    p.add_argument("--query-timeout", type=float, default=10.0, help="seconds an advisee waits for advice")
    p.add_argument("--step-timeout", type=float, default=120.0,
                   help="seconds a node waits for an observation or for the experiences it announces")
    p.add_argument("--progress-timeout", type=float, default=600.0,
                   help="fail when no episode finishes for this many seconds")
    p.add_argument("--block", type=int, default=100, help="episodes per metrics block")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--no-record", action="store_true",
                   help="do not record the messages to record/<name>.mcap (read a record with kth replay)")
    p.add_argument("--checkpoint-every", type=int, default=None, metavar="K",
                   help="every process writes its state (networks, replay buffer, counters) to checkpoints/ "
                        "after every K-th episode, atomically; the last two are kept (default: no checkpoints)")
    p.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="a Zenoh config file (JSON5) for the router and every process, e.g. TLS and user/password "
                        "authentication for multi-host runs (docs/security.md)")
    add_learner_options(p)
    p.add_argument("--resume", type=Path, default=None, metavar="DIR",
                   help="go on with the run in DIR from its last complete checkpoint, with its own config "
                        "(the other options but --no-progress are ignored)")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from launch.cmd_sweep import collect_overrides

    try:
        if args.resume is not None:
            cfg = RunConfig.resume(args.resume)
            cfg.progress = not args.no_progress
        elif args.out is None:
            raise ConfigError("--out DIR is required (or --resume DIR)")
        else:
            cfg = RunConfig(args.scenario, args.method, args.episodes, args.seed, args.out, args.switch_episode,
                            args.run_id, args.listen, args.force, args.query_timeout, args.step_timeout, args.block,
                            not args.no_progress, args.progress_timeout, record=not args.no_record,
                            checkpoint_every=args.checkpoint_every)
            cfg.env_overrides, cfg.learner, cfg.transfer = collect_overrides(args)
            cfg.zenoh_config = str(args.zenoh_config) if args.zenoh_config is not None else None
        cfg.validate()
    except ConfigError as exc:
        print(f"kth run: error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    return Launcher(cfg).run()


def standalone(argv: list[str] | None = None) -> int:
    """``python -m launch.cmd_run ...`` is ``kth run ...`` (without the other subcommands)."""
    parser = argparse.ArgumentParser(prog="kth")
    register(parser.add_subparsers(dest="command", required=True))
    return main(parser.parse_args(["run"] + (sys.argv[1:] if argv is None else list(argv))))


if __name__ == "__main__":
    sys.exit(standalone())
