"""`sai-console host`: runs an experiment's simulator stacks on this machine for an experiment
on another one, through a Zenoh router (docs/protocol.md section 11).

The experiment asks over the bus: upload a checkpoint, start a simulator or a policy node in a
stack, stop a stack. Each stack's nodes join the router in a Zenoh namespace of their own, so
stacks never hear each other; the experiment's console for the stack joins the same namespace
from its machine. A stack whose experiment has gone (its liveliness token vanished: killed,
frozen past its lease, or its link cut) is stopped here, and so is a stack whose experiment's
token this host has not seen within --owner-wait-s of its start (the experiment died while its
start was on the way), and every stack when the host stops. Only these two commands with their
validated fields are ever run: no request carries a command line.
"""

from __future__ import annotations

import hashlib
import logging
import threading
from dataclasses import replace
from pathlib import Path

from server.protocol import messages as m
from server.protocol import topics as t
from server.protocol.bus import Bus

from .config import HostConfig
from .processes import ProcessError, ProcessRig, SimArgs, policy_argv

log = logging.getLogger(__name__)


def _reply(error: str = "") -> m.Reply:
    return m.Reply(header=m.Header(stamp_ns=0, seq=0, robot=m.ENV_ID), ok=not error, error=error)


class StackHost:
    """The host's queries and its running stacks (namespace -> the experiment that asked, and
    the processes); requests are served one at a time."""

    def __init__(self, config: HostConfig) -> None:
        self.config = config
        self.name = config.name
        self.checkpoints = config.workdir / "checkpoints"
        self.logs = config.workdir / "logs"
        self.checkpoints.mkdir(parents=True, exist_ok=True)
        self._stacks: dict[str, tuple[str, ProcessRig]] = {}
        self._owners_alive: set[str] = set()  # experiments whose liveliness token is up
        self._lock = threading.Lock()
        self._stopped = threading.Event()
        self.bus = Bus(config.bus)
        for query, handler in (
            (t.HOST_UPLOAD, self._upload),
            (t.HOST_START_SIM, self._start_sim),
            (t.HOST_START_POLICY, self._start_policy),
            (t.HOST_STOP, self._stop),
        ):
            self.bus.serve(query, handler, host=self.name)  # type: ignore[arg-type]
        self.bus.watch_alive(t.liveliness_wildcard(t.Role.EXPERIMENT), self._experiment_seen)
        self.bus.declare_alive(t.Role.HOST, self.name)

    def _stack_bus(self, namespace: str) -> list[str]:
        """`--bus.*` options for a node of a stack: this host's link to the router, the stack's
        namespace, no listening endpoint of its own."""
        return replace(self.config.bus, listen=[], namespace=namespace).cli_options()

    # ------------------------------------------------------------------ queries
    def _upload(self, request: m.CheckpointUpload) -> m.Reply:
        digest = hashlib.sha256(request.data).hexdigest()
        if digest != request.sha256:
            return _reply(f"invalid: the data's sha256 is {digest}, the request says {request.sha256}")
        path = self._checkpoint_path(request.sha256, request.filename)
        with self._lock:  # two stacks of one experiment may send the same checkpoint at once
            if not path.exists():
                path.parent.mkdir(parents=True, exist_ok=True)
                partial = path.with_suffix(".partial")
                partial.write_bytes(request.data)
                partial.replace(path)  # whole or absent: a policy never loads half a checkpoint
        return _reply()

    def _checkpoint_path(self, sha256: str, filename: str) -> Path:
        # Under its hash, with its own file name: a policy node names itself after the file.
        return self.checkpoints / sha256 / filename

    def _start_sim(self, request: m.HostStartSim) -> m.Reply:
        sim = SimArgs(request.task, request.human_for, cameras=request.cameras, lockstep=request.lockstep)
        return self._spawn(request.stack, request.owner, "sim", sim.argv(self._stack_bus(request.stack)), "sim: task")

    def _start_policy(self, request: m.HostStartPolicy) -> m.Reply:
        checkpoint = None
        if request.checkpoint_sha256:
            checkpoint = self._checkpoint_path(request.checkpoint_sha256, request.checkpoint_name)
            if not checkpoint.is_file():
                return _reply(f"unknown_checkpoint: {request.checkpoint_sha256} was not uploaded to this host")
        argv = policy_argv(
            self._stack_bus(request.stack),
            request.robot,
            request.name,
            checkpoint,
            request.scripted,
            lockstep=request.lockstep,
        )
        return self._spawn(request.stack, request.owner, f"policy-{request.name}", argv, "policy: ")

    def _spawn(self, stack: str, owner: str, node: str, argv: list[str], ready: str) -> m.Reply:
        with self._lock:
            if self._stopped.is_set():
                return _reply("stopping: this host is shutting down")
            if stack in self._stacks and self._stacks[stack][0] != owner:
                return _reply(f"invalid: stack {stack} belongs to experiment {self._stacks[stack][0]}")
            if stack not in self._stacks and len(self._stacks) >= self.config.max_stacks:
                return _reply(f"busy: this host runs {self.config.max_stacks} stacks (--max-stacks)")
            new = stack not in self._stacks
            rig = self._stacks.setdefault(stack, (owner, ProcessRig(self.logs)))[1]
            try:
                rig.spawn(f"{stack.replace('/', '-')}-{node}", argv, ready)
            except ProcessError as error:
                if new:  # nothing of it runs: it holds no place
                    del self._stacks[stack]
                return _reply(f"start_failed: {error}")
            log.info("stack %s (experiment %s): %s started", stack, owner, node)
            if new and owner not in self._owners_alive:
                timer = threading.Timer(self.config.owner_wait_s, self._stop_if_owner_unseen, (owner,))
                timer.daemon = True
                timer.start()
            return _reply()

    def _stop(self, request: m.HostStop) -> m.Reply:
        with self._lock:
            entry = self._stacks.pop(request.stack, None)
        if entry is not None:
            entry[1].close()
            log.info("stack %s stopped", request.stack)
        return _reply()

    def _experiment_seen(self, key: str, alive: bool) -> None:
        owner = key.rsplit("/", 1)[-1]
        with self._lock:
            if alive:
                self._owners_alive.add(owner)
                return
            self._owners_alive.discard(owner)
        self._stop_stacks_of(owner, "is gone")

    def _stop_if_owner_unseen(self, owner: str) -> None:
        with self._lock:
            if owner in self._owners_alive:
                return
        self._stop_stacks_of(owner, f"has no liveliness token {self.config.owner_wait_s:g} s after its start")

    def _stop_stacks_of(self, owner: str, why: str) -> None:
        with self._lock:
            gone = [stack for stack, (asker, _) in self._stacks.items() if asker == owner]
            rigs = [self._stacks.pop(stack)[1] for stack in gone]
        for stack, rig in zip(gone, rigs, strict=True):
            log.warning("experiment %s %s: stopping its stack %s", owner, why, stack)
            threading.Thread(target=rig.close, name=f"stop-{stack}", daemon=True).start()

    # ------------------------------------------------------------------ lifetime
    def wait(self, timeout_s: float | None = None) -> None:
        self._stopped.wait(timeout_s)

    def stop(self) -> None:
        self._stopped.set()

    def close(self) -> None:
        self._stopped.set()
        with self._lock:
            rigs = [rig for _, rig in self._stacks.values()]
            self._stacks.clear()
        for rig in rigs:
            rig.close()
        self.bus.close()

    def run(self) -> None:
        """Serve until stop() (SIGTERM), then stop every stack."""
        try:
            self.wait()
        finally:
            self.close()
