"""The launcher of ``kth run``: starts the env server and one agent process per learner, follows the run.

It starts ``python -m env_server --listen`` as the run's router (a Zenoh peer) and one ``python -m
agent_node --connect`` per agent as its clients (subprocesses, never ``fork`` of a process with an
open session), and follows the run as one more client: it shows progress from the env server's
per-episode messages, stops every child as soon as one dies (or on Ctrl-C) and names it. The run
directory's files are listed in :mod:`launch.commands.run`.
"""

from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

from agent_node.methods import unused_transfer_options
from agent_node.node import AgentNodeConfig
from env_server.mnt_core import scenario_config
from env_server.node import EnvServerConfig
from launch.run.config import RUN_CONFIG, RunConfig
from launch.run.progress import Progress, RunScalars
from launch.run.results import closing_lines, summarize, write_failure
from launch.run.supervise import Child, failure_text, first_failed, stop_all, tail, wait_agents
from protocol import messages as m
from protocol.constants import EXIT_FAILED, EXIT_INTERRUPTED
from protocol.counters import cpu_s
from protocol.keys import Keys, agent_name
from protocol.run_files import ENV_PROCESS, write_json
from protocol.options import to_argv
from protocol.session import Inbox, SessionError, open_session
from protocol.socket_bytes import SOCKETS_DIR, SocketBytes
from protocol.stop_signals import handled, interrupt
from protocol.versions import versions

_ROOT = Path(__file__).resolve().parents[2]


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
        self.sockets = SocketBytes()  # sampled at every progress message: the router leaves first
        self.scalars: RunScalars | None = None  # --tensorboard

    def _node_options(self, name: str) -> dict:
        """The options every child takes, from the run's config (:class:`protocol.node_cli.NodeOptions` fields)."""
        cfg = self.cfg
        checkpoints = cfg.checkpoint_every is not None or cfg.resume_episode > 0
        return dict(scenario=cfg.scenario, episodes=cfg.episodes, stop_episode=cfg.stop_episode, seed=cfg.seed,
                    run_id=cfg.run_id, out=self.out,
                    env_overrides=cfg.env_overrides, zenoh_config=cfg.zenoh_config,
                    checkpoint_every=cfg.checkpoint_every,
                    checkpoint_dir=self.out / "checkpoints" if checkpoints else None,
                    resume_episode=cfg.resume_episode,
                    record=self.out / "record" / f"{name}.mcap" if cfg.record else None)

    def node_configs(self) -> list[tuple[str, EnvServerConfig | AgentNodeConfig]]:
        """(name, config) of every child: the env server first, then agent 0 .. n-1."""
        cfg = self.cfg
        out: list[tuple[str, EnvServerConfig | AgentNodeConfig]] = [(ENV_PROCESS, EnvServerConfig(
            listen=[cfg.listen], method=cfg.method, switch_episode=cfg.switch_episode, eval_every=cfg.eval_every,
            eval_episodes=cfg.eval_episodes,
            **self._node_options(ENV_PROCESS)))]
        unused = unused_transfer_options([cfg.method], cfg.transfer)  # a reading set's, for another method
        transfer = {k: v for k, v in cfg.transfer.items() if k not in unused}
        for i in range(cfg.n_agents):
            name = agent_name(i)
            out.append((name, AgentNodeConfig(agent=i, method=cfg.method, connect=[cfg.connect], learner=cfg.learner,
                                              transfer=transfer, switch_episode=cfg.switch_episode,
                                              query_timeout=cfg.query_timeout, step_timeout=cfg.step_timeout,
                                              **self._node_options(name))))
        return out

    def _commands(self) -> list[Child]:
        """Every child's command line, written from its config dataclass (the one its parser is generated from)."""
        cfg, py, logs = self.cfg, [sys.executable, "-m"], self.out / "logs"
        module = {ENV_PROCESS: "env_server"}
        return [Child(name, py + [module.get(name, "agent_node")] + to_argv(c) + cfg.extra_args.get(name, []),
                      logs / f"{name}.log") for name, c in self.node_configs()]

    def _child_env(self) -> dict[str, str]:
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(_ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
        env.setdefault("OMP_NUM_THREADS", "1")
        env.setdefault("MKL_NUM_THREADS", "1")
        env["PYTHONUNBUFFERED"] = "1"
        return env

    # ------------------------------------------------------------------ run
    def run(self) -> int:
        """Run every process to the end; the exit status (0, or why the run stopped)."""
        cfg = self.cfg
        if cfg.tensorboard is not None:
            self.scalars = RunScalars(cfg.tensorboard, cfg.method, cfg.start_episode, cfg.block, cfg.end,
                                      max(cfg.start_episode, cfg.resume_episode))
        try:
            return self._run()
        finally:
            if self.scalars is not None:
                self.scalars.close()

    def _run(self) -> int:
        cfg = self.cfg
        mnt = scenario_config(cfg.scenario, **cfg.env_overrides)
        self._prepare_dir()
        self.children = self._commands()
        env = self._child_env()
        inbox = Inbox()
        session = sub = None
        # the children are in sessions of their own: a stop signal reaches only this process, which must pass it on
        # (also when started with SIGINT ignored, as `kth run &` in a script is)
        with handled(interrupt):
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
                if cfg.from_sweep:
                    start = (f", episodes {cfg.start_episode} .. {cfg.end - 1} from the sweep {cfg.from_sweep} "
                             f"(resumed at {cfg.resume_episode})")
                print(f"kth run {cfg.run_id}: {mnt.name}, {cfg.method}, {cfg.episodes} episodes, seed {cfg.seed}"
                      f"{start}; the env server is the router on {cfg.listen}; {len(self.children)} processes; logs in "
                      f"{self.out / 'logs'}", file=sys.stderr)
                session, failure = self._connect()
                if session is not None:
                    with session:
                        sub = inbox.subscribe(session, Keys(cfg.run_id).progress, "progress")
                        try:
                            failure = self._watch(inbox, ctx=m.Context.of(mnt))
                        finally:
                            sub.undeclare()
                            self.sockets.write(self.out, "launcher")
            except KeyboardInterrupt:
                self._detected_at = time.time()
                with handled(signal.SIG_IGN):  # a second Ctrl-C must not cut the stopping short
                    stop_all(self.children)
                print("kth run: interrupted; stopped " + ", ".join(c.name for c in self.children), file=sys.stderr)
                self._write_failure("interrupted (Ctrl-C or SIGTERM)", None)
                return EXIT_INTERRUPTED
        if failure is not None:
            reason, culprit = failure
            self._detected_at = time.time()
            with handled(signal.SIG_IGN):
                stop_all(self.children)
            print(f"kth run: {reason}", file=sys.stderr)
            self._write_failure(reason, culprit)
            return EXIT_FAILED
        wall = time.perf_counter() - self.t0
        try:
            summary = summarize(self.cfg, self.children, wall, self.rejected, self._launcher_cpu)
        except (OSError, KeyError, ValueError) as exc:
            print(f"kth run: the run finished but its results are incomplete: {exc}", file=sys.stderr)
            return EXIT_FAILED
        if self.scalars is not None:
            self.scalars.finish(self.out)
        s = summary
        print(f"kth run: done in {wall:.1f} s: success {s['success_rate']:.3f}, "
              f"{s['env_steps_per_s']:.0f} env-steps/s, transfer messages "
              + ", ".join(f"{k} {v}" for k, v in s["transfer_messages"].items())
              + f"; advice timeouts {s['advice_timeouts']}; {self.out / 'summary.json'}", file=sys.stderr)
        print("\n".join(closing_lines(self.cfg)), file=sys.stderr)
        return 0

    def _connect(self, timeout: float = 60.0):
        """A client session to the env server's router, retried while it starts: (session, None), or (None, why)
        when the env server dies first or does not listen within ``timeout`` seconds."""
        env_child, cfg = self.children[0], self.cfg
        deadline = time.monotonic() + timeout
        while True:
            if env_child.code is not None:
                return None, (failure_text(env_child, [env_child]), env_child.name)
            try:
                return open_session("client", connect=[cfg.connect], config_file=cfg.zenoh_config), None
            except SessionError as exc:
                if time.monotonic() > deadline:
                    return None, (f"the env server (pid {env_child.proc.pid}) did not listen on {cfg.listen} within "
                                  f"{timeout:g} s: {exc}; log {env_child.log_path}:\n{tail(env_child.log_path)}",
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
        for stale in [*record.glob("*.mcap"), *(out / SOCKETS_DIR).glob("*.json")]:
            stale.unlink()
        if cfg.record:
            record.mkdir(exist_ok=True)
        if not cfg.resume_episode:
            for stale in (out / "logs").glob("*.log"):
                stale.unlink()
        write_json(out / RUN_CONFIG, cfg.to_json() | {"readings": cfg.readings(), "versions": versions()})

    def _watch(self, inbox: Inbox, ctx: m.Context) -> tuple[str, str | None] | None:
        """Wait for the env server to finish; if any child dies first, why and which one (None: a stall)."""
        cfg = self.cfg
        bar = Progress(cfg.end, cfg.progress, cfg.resume_episode)
        env_child = self.children[0]
        last_progress = time.monotonic()
        try:
            while True:
                item = inbox.get(0.1)
                if time.monotonic() - last_progress > cfg.progress_timeout:
                    return (f"no episode finished within {cfg.progress_timeout:g} s; the env server "
                            f"(pid {env_child.proc.pid}) seems stalled; log {env_child.log_path}:\n{tail(env_child.log_path)}",
                            None)
                while item is not None:
                    try:
                        msg = m.decode(item[2], ctx, m.Progress)
                        last_progress = time.monotonic()
                        self.progress.append(msg)
                        self.sockets.sample()
                        self._progress_cpu.append(cpu_s())
                        bar.update(msg)
                        if self.scalars is not None:
                            self.scalars.update(msg)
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
                    return wait_agents(self.children[1:])
                first = first_failed(env_child, dead)
                return failure_text(first, dead), first.name
        finally:
            bar.close()

    def _write_failure(self, reason: str, culprit: str | None) -> None:
        write_failure(self.cfg, self.children, self.progress, reason, culprit, self._detected_at,
                      time.perf_counter() - self.t0)
