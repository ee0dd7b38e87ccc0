"""The virtual machine served over the external protocol on stdin/stdout
(`planner machine virtual --stdio`; docs/machine-protocol.md).

It builds the machine exactly as ``planner run --machine virtual`` does (``stage.make_machine``
from the workspace's layer table, slices and config), so a build through this server journals
the same numbers as one in process. On top it has what a real machine adds and tests need:
machine-side latencies (a pause -> resume floor under every dwell, real sleeps before replies)
and injected faults (an error reply, a hang, a dying process, camera faults, narrower power
bounds).
"""

from __future__ import annotations

import os
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from planner.errors import PlannerError
from planner.runtime.machines import protocol as pm
from planner.runtime.machines.base import MachineError

FRAME_RING = 8  # frame files kept; the planner reads each before its next request


@dataclass(frozen=True)
class ServerOptions:
    work: Path
    config: Path | None = None
    seed: int | None = None  # None: the planner's, from start (0 if it sends none)
    latency_pause_s: float = 0.0  # pause -> resume round trip: floor under every hold [machine s]
    latency_call_s: float = 0.0  # real sleep before each reply [s]
    heartbeat_s: float = 1.0
    frames_dir: Path | None = None
    fail_at_layer: int | None = None
    hang_at_layer: int | None = None
    die_at_layer: int | None = None
    camera_faults: dict[int, str] = field(default_factory=dict)
    power_min_w: float | None = None
    power_max_w: float | None = None
    timeouts_s: dict[str, float] = field(default_factory=dict)
    transcript: Path | None = None


def build_virtual(opts: ServerOptions):
    """The workspace's virtual machine, as ``planner run --machine virtual`` builds it."""
    from planner.artefacts.layers import LayerTable
    from planner.config import load_config
    from planner.runtime.stage import RunOptions, _loops, make_machine
    from planner.workspace import Workspace

    cfg, _ = load_config(opts.work, opts.config)
    ws = Workspace(opts.work)
    table = LayerTable.from_csv(ws.require("layers.csv", "planner slice PART.stl"))
    loops = _loops(ws, cfg)
    run_opts = RunOptions(mode="uncontrolled", seed=0 if opts.seed is None else opts.seed,
                          faults=dict(opts.camera_faults) or None)
    machine = make_machine(run_opts, cfg, table, loops)
    if opts.power_min_w is not None:
        machine.power_min_w = float(opts.power_min_w)
    if opts.power_max_w is not None:
        machine.power_max_w = float(opts.power_max_w)
    if machine.power_min_w > machine.power_max_w:
        raise PlannerError(f"--power-min {machine.power_min_w:g} W is above --power-max {machine.power_max_w:g} W")
    return machine, cfg, table


class _Wire:
    """stdout, one line at a time, shared by the replies and the heartbeat thread."""

    def __init__(self, out):
        self.out = out
        self.lock = threading.Lock()

    def send(self, msg: dict) -> None:
        line = pm.encode(msg)
        with self.lock:
            self.out.write(line)
            self.out.flush()


class VirtualServer:
    def __init__(self, opts: ServerOptions, wire: _Wire):
        self.opts = opts
        self.wire = wire
        self.machine = None
        self.table = None
        self.cfg = None
        self.not_ready: str | None = None
        self.status = "idle"
        self.next_layer = 1
        self.last_layer = 0
        self.pending_restore = False
        self.hung = False
        self._busy_id: int | None = None  # request in progress: the heartbeat thread speaks for it
        self._frames_dir: Path | None = None
        self._own_frames = False
        self._n_frames = 0
        self._transcript = open(opts.transcript, "a", encoding="utf-8") if opts.transcript else None

    # -- life cycle ------------------------------------------------------------------------------

    def setup(self) -> None:
        try:
            self.machine, self.cfg, self.table = build_virtual(self.opts)
        except PlannerError as exc:
            # Still serve: every request gets this error, so the planner shows why.
            self.not_ready = f"virtual machine: {exc.message}"
            print(f"planner machine virtual: {exc.message}", file=sys.stderr, flush=True)
            return
        self.last_layer = max(self.machine.plate.n_layers(p) for p in self.table.parts)
        if self.opts.frames_dir is not None:
            self._frames_dir = Path(self.opts.frames_dir)
            self._frames_dir.mkdir(parents=True, exist_ok=True)
        else:
            self._frames_dir = Path(tempfile.mkdtemp(prefix="planner-frames-"))
            self._own_frames = True

    def close(self) -> None:
        if self._own_frames and self._frames_dir is not None:
            for f in self._frames_dir.glob("*"):
                f.unlink(missing_ok=True)
            self._frames_dir.rmdir()
        if self._transcript is not None:
            self._transcript.close()

    def serve(self, stdin) -> int:
        hb = threading.Thread(target=self._heartbeats, daemon=True)
        hb.start()
        for raw in stdin:
            if self._transcript is not None:
                self._transcript.write(raw if raw.endswith("\n") else raw + "\n")
                self._transcript.flush()
            if self.hung:
                continue  # a hung machine reads but never answers
            reply = self.handle_line(raw)
            if reply is not None and not self.hung:
                self.wire.send(reply)
        # stdin closed: the planner is gone; the laser goes off with us.
        if self.machine is not None:
            self.machine.stop()
        return 0

    def _heartbeats(self) -> None:
        h = self.opts.heartbeat_s
        if not h > 0:
            return
        while True:
            time.sleep(h)
            busy = self._busy_id
            if busy is not None and not self.hung:
                self.wire.send(pm.event("heartbeat", id=busy, time_s=self._now(), status=self.status,
                                        layer=self.next_layer))

    # -- one request ---------------------------------------------------------------------------------

    def handle_line(self, raw: str) -> dict | None:
        id_ = None
        try:
            msg = pm.decode(raw)
            id_ = msg.get("id") if isinstance(msg.get("id"), int) else None
            id_, op = pm.check_request(msg)
        except pm.ProtocolError as exc:
            return pm.error(id_, exc.code, exc.message)
        self._busy_id = id_
        try:
            if self.not_ready is not None:
                return pm.error(id_, "not_ready", self.not_ready)
            try:
                fields = getattr(self, f"op_{op}")(msg)
            except pm.ProtocolError as exc:
                return pm.error(id_, exc.code, exc.message)
            except MachineError as exc:
                return pm.error(id_, "machine_fault", str(exc))
            if fields is None:  # hung or dying
                return None
            if self.opts.latency_call_s > 0:
                time.sleep(self.opts.latency_call_s)  # heartbeats go on meanwhile
            if op != "hello":
                fields.setdefault("time_s", self._now())
            return pm.ok(id_, **fields)
        finally:
            self._busy_id = None

    def _now(self) -> float:
        return float(self.machine.now_s()) if self.machine is not None else 0.0

    def _need(self, *statuses: str) -> None:
        if self.status not in statuses:
            raise pm.ProtocolError(f"virtual machine is {self.status}; this needs it {' or '.join(statuses)}",
                                   "bad_state")

    def _layer(self, msg: dict) -> int:
        k = msg["layer"]
        if k != self.next_layer:
            raise pm.ProtocolError(f"virtual machine: layer {k} asked, the next layer is {self.next_layer}",
                                   "layer_mismatch")
        return k

    # -- the ops -------------------------------------------------------------------------------------

    def op_hello(self, msg: dict) -> dict:
        if msg["protocol"] != pm.PROTOCOL:
            raise pm.ProtocolError(f"virtual machine speaks {pm.PROTOCOL}, not {msg['protocol']}",
                                   "unsupported_protocol")
        m, cfg = self.machine, self.cfg
        return {
            "protocol": pm.PROTOCOL, "machine": "virtual",
            "capabilities": {
                "parts": [{"id": p, "layers": int(m.plate.n_layers(p))} for p in self.table.parts],
                "bounds": {"power_w": [m.power_min_w, m.power_max_w]},
                "clock": "simulated", "state": True,
                "frame": {"formats": ["npy"], "shape": [cfg.camera.height_px, cfg.camera.width_px],
                          "dtype": "float32", "unit": "K, radiant"},
                "latencies_s": {"pause": m.latencies.pause_s, "dwell_floor": self.opts.latency_pause_s,
                                "snapshot": m.latencies.snapshot_s, "recoat": m.latencies.recoat_s,
                                "call": self.opts.latency_call_s},
                "heartbeat_s": self.opts.heartbeat_s,
                "timeouts_s": dict(self.opts.timeouts_s),
            },
        }

    def op_start(self, msg: dict) -> dict:
        self._need("idle", "paused", "stopped", "finished")
        missing = sorted(set(self.table.parts) - set(msg["parts"]))
        extra = sorted(set(msg["parts"]) - set(self.table.parts))
        if missing or extra:
            raise pm.ProtocolError(f"virtual machine holds parts {', '.join(self.table.parts)}; the job names "
                                   f"{', '.join(msg['parts'])}", "bad_request")
        first, last = msg["layers"]
        if first != 1 or last != self.last_layer:
            raise pm.ProtocolError(f"virtual machine: job layers {first}..{last}, the plate has 1..{self.last_layer}",
                                   "bad_request")
        seed = msg.get("seed")
        if self.opts.seed is None and seed is not None and seed != self.machine.seed:
            # The run's seed (planner run --seed): the same noise as the run's own virtual machine.
            self.machine, self.cfg, self.table = build_virtual(replace(self.opts, seed=int(seed)))
        resume = msg["resume_from_layer"]
        self.next_layer = first if resume is None else int(resume)
        self.pending_restore = resume is not None and resume > first
        self.machine.start_job(first)
        self.status = "paused"
        return {"layer": self.next_layer, "status": self.status}

    def op_set_power(self, msg: dict) -> dict:
        self._need("paused")
        self._layer(msg)
        power = msg["power_w"]
        missing = [p for p in self.table.parts if p not in power]
        if missing:
            raise pm.ProtocolError(f"set_power: no power for part(s) {', '.join(missing)}")
        lo, hi = self.machine.power_min_w, self.machine.power_max_w
        for p in self.table.parts:
            if not lo - 1e-9 <= power[p] <= hi + 1e-9:
                raise pm.ProtocolError(f"virtual machine: power {power[p]:g} W for {p} outside its bounds "
                                       f"[{lo:g}, {hi:g}] W", "out_of_bounds")
        pause = self.machine.set_power({p: float(power[p]) for p in self.table.parts})
        return {"pause_s": float(pause)}

    def op_run_layer(self, msg: dict) -> dict | None:
        self._need("paused")
        k = self._layer(msg)
        if self.pending_restore:
            raise pm.ProtocolError(f"virtual machine: resuming at layer {k} needs its state (restore)", "no_state")
        if self.opts.die_at_layer == k:
            print(f"virtual machine: dying at layer {k} (--die-at-layer)", file=sys.stderr, flush=True)
            self.close()  # a real crash would leave its frames behind; tests should not
            os._exit(3)
        if self.opts.hang_at_layer == k:
            print(f"virtual machine: hanging at layer {k} (--hang-at-layer)", file=sys.stderr, flush=True)
            self.hung = True
            return None
        if self.opts.fail_at_layer == k:
            raise MachineError(f"virtual machine: injected fault at layer {k} (--fail-at-layer)")
        self.status = "running"
        try:
            done = self.machine.run_layer()
        finally:
            self.status = "paused"
        self.next_layer = k + 1
        if k >= self.last_layer:
            self.status = "finished"
        return {"layer": k, "t_start_s": done.t_start_s, "t_exposed_s": done.t_exposed_s,
                "t_recoated_s": done.t_recoated_s, "status": self.status}

    def op_hold(self, msg: dict) -> dict:
        self._need("paused", "finished")
        seconds = float(msg["seconds"])
        if seconds > 0:
            # The machine cannot resume sooner than its pause -> resume round trip.
            seconds = max(seconds, self.opts.latency_pause_s)
        t0 = self.machine.now_s()
        self.machine.hold(seconds)
        return {"held_s": self.machine.now_s() - t0}

    def op_snapshot(self, msg: dict) -> dict:
        self._need("idle", "paused", "finished")
        snap = self.machine.snapshot()
        path = None
        if snap.frame is not None:
            n = self._n_frames
            self._n_frames += 1
            path = self._frames_dir / f"frame-{n:06d}.npy"
            _write_frame(path, snap.frame)
            if n >= FRAME_RING:
                (self._frames_dir / f"frame-{n - FRAME_RING:06d}.npy").unlink(missing_ok=True)
        return {"frame": None if path is None else str(path.resolve()), "frame_time_s": float(snap.time_s),
                "seq": int(snap.seq)}

    def op_state(self, msg: dict) -> dict:
        return {"blob": pm.b64encode(self.machine.state())}

    def op_restore(self, msg: dict) -> dict:
        self._need("paused")
        blob = pm.b64decode(msg["blob"])
        if blob is None:
            raise pm.ProtocolError("virtual machine: restore needs its state; it cannot resume by layer number",
                                   "no_state")
        try:
            self.machine.restore(blob, int(msg["layer"]))
        except MachineError as exc:
            raise pm.ProtocolError(str(exc), "no_state") from None
        except Exception as exc:  # a blob of another machine or plate
            raise pm.ProtocolError(f"virtual machine: state does not fit this plate ({exc})", "no_state") from None
        self.pending_restore = False
        self.next_layer = int(msg["layer"]) + 1
        return {"layer": self.next_layer}

    def op_ping(self, msg: dict) -> dict:
        return {"status": self.status, "layer": self.next_layer}

    def op_stop(self, msg: dict) -> dict:
        self.machine.stop()
        self.status = "stopped"
        return {"status": self.status}


def _write_frame(path: Path, frame: np.ndarray) -> None:
    """Atomic for the reader (temporary name, then rename); no fsync: a frame is read at once and
    worthless after a crash. A new name per frame: renaming over an existing file costs ~3 ms
    on ext4 (it flushes the data first), a fresh name ~0.5 ms."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as fh:
        np.save(fh, np.asarray(frame, dtype=np.float32), allow_pickle=False)
    os.replace(tmp, path)


def serve_stdio(opts: ServerOptions) -> int:
    """Serve until stdin closes. stdout carries only the protocol: anything else printed goes
    to stderr."""
    out = os.fdopen(os.dup(sys.stdout.fileno()), "w", encoding="utf-8", buffering=1)
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())
    sys.stdout = sys.stderr
    server = VirtualServer(opts, _Wire(out))
    try:
        server.setup()
        return server.serve(sys.stdin)
    finally:
        server.close()


def parse_camera_faults(values: list[str]) -> dict[int, str]:
    """``--camera-fault INDEX:KIND`` (repeatable) -> {snapshot index: kind}."""
    from planner.runtime.virtual.frame_faults import FAULT_KINDS

    out = {}
    for v in values:
        index, _, kind = v.partition(":")
        try:
            i = int(index)
        except ValueError:
            i = -1
        if i < 0 or kind not in FAULT_KINDS:
            raise PlannerError(f"--camera-fault {v!r}: expected INDEX:KIND, INDEX >= 0 and KIND one of "
                               f"{', '.join(FAULT_KINDS)}")
        out[i] = kind
    return out


def parse_timeouts(values: list[str]) -> dict[str, float]:
    """``--timeout OP=SECONDS`` (repeatable) -> {op: seconds}."""
    out = {}
    for v in values:
        op, _, sec = v.partition("=")
        try:
            s = float(sec)
        except ValueError:
            s = float("nan")
        if op not in pm.DEFAULT_TIMEOUTS_S or not s > 0:
            raise PlannerError(f"--timeout {v!r}: expected OP=SECONDS, SECONDS > 0 and OP one of "
                               f"{', '.join(pm.DEFAULT_TIMEOUTS_S)}")
        out[op] = s
    return out
