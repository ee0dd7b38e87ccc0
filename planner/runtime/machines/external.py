"""A machine behind a program: ``--machine 'exec:COMMAND'`` (docs/machine-protocol.md).

The program is started with pipes on stdin and stdout (its stderr goes to a log file), the
handshake checks the protocol version and that the machine holds this layer table's job, and
then every call of the Machine interface is one request and one reply. A reader thread puts
the program's lines on a queue, so every wait has a deadline: the op's timeout, or three
missed heartbeats of a machine that promised them. An error reply, a timeout, a line that
breaks the protocol or the program exiting raise :class:`MachineError` with one clear message;
the run loop then stops (``stop`` is still sent if the program is alive) and the journal keeps
every committed layer.
"""

from __future__ import annotations

import os
import queue
import shlex
import subprocess
import tempfile
import threading
import time
import weakref
from pathlib import Path

import planner
from planner.errors import PlannerError
from planner.runtime.camera.frame_files import load_frame
from planner.runtime.machines import protocol as pm
from planner.runtime.machines.base import Capabilities, LayerDone, MachineError, Snapshot

EXIT_GRACE_S = 5.0  # after stdin closes, before SIGTERM
KILL_GRACE_S = 2.0  # after SIGTERM, before SIGKILL
MAX_WAIT_SLICE_S = 60.0  # the longest single wait for a line; a longer deadline is waited in slices
STOP_AFTER_FAULT_S = 2.0  # a machine that just failed gets this long to acknowledge stop
INTERRUPT_POLL_S = 0.1  # how often a hold in progress looks for a stop request
CLOCK_SLACK_S = 1e-6  # a machine's time_s may repeat (a simulated clock), never go back by more


class _Interrupted(Exception):
    """A stop request while waiting for a reply: the reply comes later and is ignored as late."""


class ExternalMachine:
    def __init__(self, command: str, cfg, table, seed: int | None = None):
        try:
            argv = shlex.split(command)
        except ValueError as exc:
            raise PlannerError(f"--machine exec:{command}: cannot split the command ({exc})") from None
        if not argv:
            raise PlannerError("--machine exec:: no command given")
        self.command = command
        self.seed = seed  # the run's --seed, sent with start (a simulated machine's noise; a real one ignores it)
        self.cfg = cfg
        self.table = table
        self.parts = list(table.parts)
        self.n_layers = {p: len(table.of_part(p)) for p in self.parts}
        self.n_plate = max(self.n_layers.values())
        self.name = Path(argv[0]).name
        self.info: pm.MachineInfo | None = None
        self._id = 0
        self._last_time_s = 0.0
        self._clock_offset_s = 0.0  # added to the machine's times: see continue_clock
        self._t_mono = time.monotonic()
        self._next = 1
        self._failed = False
        self._closed = False
        self._log_cited = False
        self._stop_acknowledged = False

        fd, log = tempfile.mkstemp(prefix="planner-machine-", suffix=".log")
        self.log_path = Path(log)
        self._log = os.fdopen(fd, "ab", buffering=0)
        self._log.write(f"# planner {planner.__version__}: {command}\n".encode())
        try:
            self.proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._log,
                                         close_fds=True)
        except OSError as exc:
            self._log.close()
            self.log_path.unlink(missing_ok=True)  # a start that failed leaves no log behind (issue 17)
            raise PlannerError(f"--machine exec:{command}: cannot start {argv[0]} ({exc.strerror or exc})") from None
        self._lines: queue.Queue = queue.Queue()
        threading.Thread(target=_read_lines, args=(self.proc.stdout, self._lines), daemon=True).start()
        # The program must not outlive the planner, whatever path leaves this object behind.
        self._finalizer = weakref.finalize(self, _reap, self.proc, self._log)
        try:
            self._handshake()
        except (MachineError, PlannerError) as exc:
            self._kill()
            msg = exc.message if isinstance(exc, PlannerError) else str(exc)
            # A start that failed leaves no log behind in the temporary folder (issue 17): the
            # message quotes the machine's last stderr line instead of citing the file.
            self.log_path.unlink(missing_ok=True)
            raise PlannerError(f"--machine exec:{command}: {msg}") from None

    # -- handshake ------------------------------------------------------------------------------

    def _handshake(self) -> None:
        reply = self._call("hello", protocol=pm.PROTOCOL, client=f"planner {planner.__version__}")
        if reply["protocol"] != pm.PROTOCOL:
            raise PlannerError(f"machine {reply['machine']} speaks {reply['protocol']}; planner speaks {pm.PROTOCOL}")
        try:
            info = pm.parse_hello(reply)
        except pm.ProtocolError as exc:
            raise PlannerError(f"machine {reply['machine']}: {exc.message}") from None
        self.name = info.name
        if info.parts != self.n_layers:
            def show(d):
                return ", ".join(f"{p} ({n} layers)" for p, n in d.items())

            raise PlannerError(f"machine {info.name} holds parts {show(info.parts)}; the layer table has "
                               f"{show(self.n_layers)}: load this workspace's job on the machine")
        shape = (self.cfg.camera.height_px, self.cfg.camera.width_px)
        if info.frame_shape is not None and tuple(info.frame_shape) != shape:
            raise PlannerError(f"machine {info.name} sends {info.frame_shape[0]} x {info.frame_shape[1]} px frames; "
                               f"the camera config expects {shape[0]} x {shape[1]} (camera.height_px x camera.width_px)")
        readable = {"npy", "tif", "tiff"}
        if not readable & {f.lower().lstrip(".") for f in info.frame_formats}:
            raise PlannerError(f"machine {info.name} writes frames as {', '.join(info.frame_formats)}; "
                               "planner reads npy or tiff")
        p = self.cfg.process
        if info.power_max_w < p.power_min_w or info.power_min_w > p.power_max_w:
            raise PlannerError(f"machine {info.name} takes powers {info.power_min_w:g}..{info.power_max_w:g} W, "
                               f"outside the process window {p.power_min_w:g}..{p.power_max_w:g} W")
        self.info = info

    # -- one request, one reply ----------------------------------------------------------------------

    @property
    def _who(self) -> str:
        return f"machine {self.name}"

    def _timeout(self, op: str) -> float:
        given = self.info.timeouts_s if self.info is not None else {}
        return float(given.get(op, pm.DEFAULT_TIMEOUTS_S[op]))

    def _call(self, op: str, timeout: float | None = None, what: str = "", interrupt=None, **fields) -> dict:
        if self._closed:
            raise MachineError(f"{self._who}: the session is closed (after stop)")
        self._id += 1
        id_ = self._id
        line = pm.encode(pm.request(id_, op, **fields)).encode("utf-8")
        where = f"{op}{what}"
        try:
            self.proc.stdin.write(line)
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError, ValueError):
            raise self._vanished(where) from None
        timeout = self._timeout(op) if timeout is None else timeout
        hb = self.info.heartbeat_s if self.info is not None else 0.0
        t0 = time.monotonic()
        deadline = t0 + timeout
        last_line = t0
        while True:
            if interrupt is not None and interrupt():
                raise _Interrupted()
            now = time.monotonic()
            live_until = last_line + pm.HEARTBEATS_MISSED * hb if hb > 0 else deadline
            wait = min(deadline, live_until) - now
            if interrupt is not None and wait > 0:
                wait = min(wait, INTERRUPT_POLL_S)
            if wait <= 0:
                self._failed = True
                why = (f"{pm.HEARTBEATS_MISSED} heartbeats of {hb:g} s missed" if live_until < deadline
                       else f"timeout of {op}: {timeout:g} s")
                raise MachineError(f"{self._who}: no reply to {where} within {now - t0:.1f} s ({why})"
                                   f"{self._logref()}")
            try:
                # In slices: a machine may advertise any timeout (1e300 s), and a lock's wait
                # overflows past ~2**63 ns (OverflowError: timestamp out of range).
                raw = self._lines.get(timeout=min(wait, MAX_WAIT_SLICE_S))
            except queue.Empty:
                continue
            if raw is None:
                raise self._vanished(where)
            last_line = time.monotonic()
            try:
                msg = pm.decode(raw)
            except pm.ProtocolError as exc:
                self._failed = True
                raise MachineError(f"{self._who}: {where}: a line that breaks the protocol: {exc.message}"
                                   f"{self._logref()}") from None
            if "event" in msg and "ok" not in msg:
                self._event(msg)
                continue
            rid = msg.get("id")
            if isinstance(rid, int) and not isinstance(rid, bool) and rid < id_:
                self._note(f"late reply to request {rid} ignored")
                continue
            if rid != id_:
                self._failed = True
                raise MachineError(f"{self._who}: {where}: reply for request {rid!r}, expected {id_}")
            try:
                res = pm.check_reply(msg, op, id_)
            except pm.MachineReplyError as exc:
                self._failed = True
                raise MachineError(f"{self._who}: {where} failed: {exc.code}: {exc.message}") from None
            except pm.ProtocolError as exc:
                self._failed = True
                raise MachineError(f"{self._who}: {exc.message}") from None
            if "time_s" in res:
                t = float(res["time_s"])
                if t < self._last_time_s - CLOCK_SLACK_S and op not in ("hello", "start", "stop"):
                    # Layer times, dwells and the build time are differences of the machine's
                    # clock: one that goes back journals impossible layers (issue 18). A stop's
                    # reply journals nothing; what it says is that the laser is off.
                    self._failed = True
                    raise MachineError(f"{self._who}: {where}: time_s {t:g} s is {self._last_time_s - t:g} s before the last "
                                       f"reply's {self._last_time_s:g} s: the machine's clock must not go backwards")
                self._last_time_s = t
                self._t_mono = time.monotonic()
            return res

    def _logref(self, tail: bool = True) -> str:
        """'; machine log PATH' for an error message, which keeps the log for the user. Before
        the handshake is through the log goes with the failed start, so the message carries the
        machine's last stderr line instead (``tail``), if it wrote one."""
        if self.info is None:
            last = _last_line(self.log_path) if tail else ""
            return f"; its stderr ended: {last}" if last else ""
        self._log_cited = True  # an error message points at it: keep it
        return f"; machine log {self.log_path}"

    def _event(self, msg: dict) -> None:
        if msg.get("event") == "log":
            self._note(f"{msg.get('level', 'info')}: {msg.get('message', '')}")

    def _note(self, text: str) -> None:
        try:
            self._log.write(f"# planner: {text}\n".encode())
        except (OSError, ValueError):
            pass

    def _vanished(self, where: str) -> MachineError:
        self._failed = True
        try:
            rc = self.proc.wait(timeout=1.0)
            how = f"exited with code {rc}"
        except subprocess.TimeoutExpired:
            how = "closed its stdout"
        tail = _last_line(self.log_path)
        return MachineError(f"{self._who}: the machine process {how} during {where}"
                            f"{': ' + tail if tail else ''}{self._logref(tail=False)}")

    # -- the Machine interface -----------------------------------------------------------------------------

    def capabilities(self) -> Capabilities:
        i = self.info
        return Capabilities(tuple(i.parts), i.power_min_w, i.power_max_w, dict(i.parts), name=i.name,
                            version=i.protocol, resumes_from_state=bool(i.state))

    def _start(self, resume_from_layer: int | None) -> None:
        res = self._call("start", parts=self.parts, layers=[1, self.n_plate], resume_from_layer=resume_from_layer,
                         seed=self.seed)
        expected = resume_from_layer or 1
        if res["layer"] != expected:
            self._failed = True
            raise MachineError(f"{self._who}: job started at layer {res['layer']}, expected {expected}")
        self._next = expected

    def start_job(self, first_layer: int = 1) -> None:
        self._start(None if first_layer <= 1 else int(first_layer))

    def set_power(self, power_w: dict[str, float]) -> float:
        lo, hi = self.info.power_min_w, self.info.power_max_w
        for part in self.parts:
            if part not in power_w:
                raise MachineError(f"{self._who}: no power for part {part} at layer {self._next}")
            p = float(power_w[part])
            if not lo - 1e-9 <= p <= hi + 1e-9:
                raise MachineError(f"{self._who}: power {p:g} W for {part} at layer {self._next} is outside the "
                                   f"machine's bounds [{lo:g}, {hi:g}] W; not sent")
        res = self._call("set_power", what=f" (layer {self._next})", layer=self._next,
                         power_w={p: float(power_w[p]) for p in self.parts})
        return float(res["pause_s"])

    def run_layer(self, interrupt=None) -> LayerDone:  # a real layer is finished once started
        k = self._next
        res = self._call("run_layer", what=f" (layer {k})", layer=k)
        if res["layer"] != k:
            self._failed = True
            raise MachineError(f"{self._who}: ran layer {res['layer']}, asked for layer {k}")
        times = [float(res[f]) for f in ("t_start_s", "t_exposed_s", "t_recoated_s")]
        if not times[0] <= times[1] <= times[2] <= self._last_time_s + CLOCK_SLACK_S:
            self._failed = True
            raise MachineError(f"{self._who}: run_layer (layer {k}): t_start_s {times[0]:g}, t_exposed_s {times[1]:g}, "
                               f"t_recoated_s {times[2]:g} and time_s {self._last_time_s:g} s are not in order: the machine's "
                               "clock must not go backwards")
        self._next = k + 1
        return LayerDone(k, *(t + self._clock_offset_s for t in times))

    def hold(self, seconds: float, interrupt=None) -> bool:
        if interrupt is not None and interrupt():
            return False
        if seconds > 0:
            try:
                self._call("hold", timeout=self._timeout("hold") + float(seconds), what=f" (after layer {self._next - 1})",
                           interrupt=interrupt, seconds=float(seconds))
            except _Interrupted:
                return False  # the stop request that follows ends the session (stop ignores the late reply)
        return True

    def snapshot(self) -> Snapshot:
        res = self._call("snapshot")
        frame = why = None
        if res["frame"] is not None:
            try:
                frame = load_frame(res["frame"], self.cfg.camera,
                                   dtype=self.info.frame_dtype if self.info is not None else None)
            except PlannerError as exc:
                # An unreadable frame is a camera fault like a dropped one: the run loop retries.
                why = exc.message
                self._note(f"frame dropped: {why}")
        return Snapshot(frame, float(res["frame_time_s"]) + self._clock_offset_s, int(res["seq"]), why)

    def now_s(self) -> float:
        if self.info is not None and self.info.clock == "real":
            return self._last_time_s + self._clock_offset_s + (time.monotonic() - self._t_mono)
        return self._last_time_s + self._clock_offset_s

    def continue_clock(self, after_s: float) -> float:
        """A resumed session whose clock starts below the run's (a machine without state that
        counts from 0 again) reports its times from ``after_s`` on: the journal's layer times,
        pauses and build time stay differences of one clock."""
        behind = float(after_s) - self._last_time_s
        if behind > CLOCK_SLACK_S:
            self._clock_offset_s = behind
            self._note(f"the machine's clock restarted at {self._last_time_s:g} s on resume; its times are taken "
                       f"from the run's {float(after_s):g} s on")
        return self._clock_offset_s

    def state(self) -> bytes | None:
        if not self.info.state:
            return None  # a real machine resumes by layer number
        res = self._call("state")
        try:
            return pm.b64decode(res["blob"])
        except pm.ProtocolError as exc:
            self._failed = True
            raise MachineError(f"{self._who}: state: {exc.message}") from None

    def restore(self, state: bytes | None, layer: int) -> None:
        """Continue after ``layer``: a new job from layer + 1, with the saved state if the machine takes one."""
        self._start(int(layer) + 1)
        if self.info.state:
            res = self._call("restore", what=f" (after layer {layer})", blob=pm.b64encode(state), layer=int(layer))
            if res["layer"] != layer + 1:
                self._failed = True
                raise MachineError(f"{self._who}: restored to layer {res['layer']}, expected {layer + 1}")

    def stop(self) -> None:
        """Laser off and end of the session; safe to call twice."""
        if self._closed:
            return
        try:
            if self.proc.poll() is None:
                timeout = STOP_AFTER_FAULT_S if self._failed else self._timeout("stop")
                try:
                    self._call("stop", timeout=timeout, reason="after a fault" if self._failed else "end of run")
                    self._stop_acknowledged = True
                except MachineError as exc:
                    self._note(f"stop not acknowledged: {exc}")
                    self._failed = True
        finally:
            self._closed = True
            self._kill()
            if not self._log_cited:
                self.log_path.unlink(missing_ok=True)

    def laser_off_confirmed(self) -> bool:
        return self._stop_acknowledged

    def _kill(self) -> None:
        self._finalizer()


def _read_lines(stream, out: queue.Queue) -> None:
    try:
        for line in iter(lambda: stream.readline(pm.MAX_LINE_BYTES + 1), b""):
            out.put(line)
    except (OSError, ValueError):
        pass
    out.put(None)


def _reap(proc: subprocess.Popen, log) -> None:
    """Close stdin (the program's cue to exit), then SIGTERM, then SIGKILL."""
    try:
        if proc.stdin is not None:
            proc.stdin.close()
    except OSError:
        pass
    try:
        proc.wait(timeout=EXIT_GRACE_S if proc.poll() is None else 0)
    except subprocess.TimeoutExpired:
        proc.terminate()
        try:
            proc.wait(timeout=KILL_GRACE_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    try:
        log.close()
    except OSError:
        pass


def _last_line(path: Path) -> str:
    try:
        with open(path, "rb") as fh:
            fh.seek(max(0, os.path.getsize(path) - 4096))
            lines = [ln.strip() for ln in fh.read().decode("utf-8", "replace").splitlines()]
    except OSError:
        return ""
    lines = [ln for ln in lines if ln and not ln.startswith("# ")]
    return lines[-1][:200] if lines else ""
