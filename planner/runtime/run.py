"""The run loop: drive a machine layer by layer, read the camera, decide, journal.

Per plate layer k (docs/domain.md, "The switched controller")::

    decide the powers of layer k  ->  set_power (a pause if changed)  ->  run_layer
    (exposure of each part, recoat)  ->  snapshot: pre-dwell temperature  ->  dwell, in
    snapshot cycles; the last reading is ILT_{k+1}  ->  commit layer k to the journal

The policy (what power, how long to dwell) is a :class:`planner.runtime.policy.Policy`: a
fixed schedule for the open-loop modes, the switched controller for the closed-loop ones. The
loop does no I/O but the journal's one commit per layer; everything needed to continue after a
kill (machine state, policy state, the pending ILT) is in that commit.
"""

from __future__ import annotations

import math
import signal
from dataclasses import dataclass
from typing import Callable

import numpy as np

from planner.errors import PlannerError
from planner.runtime import camera as cam
from planner.runtime.blind import CameraLoss, CameraLost
from planner.runtime.journal import Journal, LayerRecord
from planner.runtime.machines.base import LayerInterrupted, Snapshot
from planner.runtime.policy import COOLING, MIXED, Decision, Policy

MAX_READ_RETRIES = 3
# A part being built reads warmer through the fresh powder than the powder beside it; one whose ILT
# is within ABOVE_BED_MIN_K [K] of it (median over its first ABOVE_BED_LAYERS layers after the
# buffer) is read from somewhere else: a camera geometry that puts its region of interest off it.
ABOVE_BED_MIN_K = 20.0
ABOVE_BED_LAYERS = 10


@dataclass(frozen=True)
class RunContext:
    parts: list[str]
    n_layers: dict[str, int]
    exposure_s: dict[str, np.ndarray]  # per part, per layer (own scan)
    support_energy_j: dict[str, np.ndarray]
    t_ref_k: dict[str, float]
    snapshot_s: float
    max_idt_s: float
    power_min_w: float
    power_max_w: float
    loops: dict[str, list[list[np.ndarray]]]  # per part, per layer: section loops [mm] (ROIs)
    # What the planning model counts of the machine's time (planner.runtime.timing): each part's
    # supports' scan per layer [s], the recoat [s] and the pause before a power change [s].
    support_exposure_s: dict[str, np.ndarray] | None = None
    recoat_s: float = float("nan")
    controller_pause_s: float = float("nan")
    buffer_layers: int = 0  # the layers before control (the camera's check on the ROIs starts after them)


class Reader:
    """ILT of every part from a snapshot: ROIs of the current top sections, the powder
    calibration (frames are taken after recoating, through powder)."""

    def __init__(self, ctx: RunContext, params: cam.CameraParams, state: dict | None = None):
        self.ctx = ctx
        self.params = params
        self.homography = cam.camera_homography(params)
        self.calib = cam.calibration(params, "powder")
        self._layer = -1
        self._rois: tuple = ()
        self._boxes: dict[str, tuple[int, int, int, int]] = {}  # every part's box in the frame, read or not
        # What the off-part check decides on, kept with the run's state so that a resumed run
        # decides as an uninterrupted one: per part, ILT - the powder beside it [K] of the first
        # reading of each of its first ABOVE_BED_LAYERS layers after the buffer, and the parts judged.
        self._bed_layer = -1
        self._first_after: dict[str, list[float]] = {p: [] for p in ctx.parts}
        self._off_part_said: set[str] = set()
        self.restore(state)

    def rois(self, layer: int):
        """(ROIs that can be read, {part: why not} for the others) of the layer's sections."""
        if layer != self._layer:
            rois, unreadable, boxes = [], {}, {}
            for p in self.ctx.parts:
                loops = self.ctx.loops[p][min(layer, len(self.ctx.loops[p])) - 1]
                try:
                    rois.append(cam.roi_from_section(p, loops, self.homography, self.params))
                    boxes[p] = rois[-1].box
                except cam.RoiError as exc:
                    unreadable[p] = exc.message
                    boxes[p] = self._box(loops)
            self._rois = (tuple(rois), unreadable)
            self._boxes = {p: b for p, b in boxes.items() if b is not None}
            self._layer = layer
        return self._rois

    def _box(self, loops) -> tuple[int, int, int, int] | None:
        """Rows and columns (r0, r1, c0, c1) a section too small to read covers in the frame,
        grown by the optics' blur; None where it maps to no pixel."""
        try:
            px = np.concatenate([cam.mm_to_px(self.homography, np.asarray(a, float)) for a in loops])
        except ValueError:
            return None
        if not np.isfinite(px).all():
            return None
        (umin, vmin), (umax, vmax), b = px.min(axis=0), px.max(axis=0), self.params.edge_blur_px + 1
        return (max(0, int(np.floor(vmin)) - b), max(0, int(np.ceil(vmax)) + 1 + b),
                max(0, int(np.floor(umin)) - b), max(0, int(np.ceil(umax)) + 1 + b))

    def above_bed_k(self) -> dict[str, float]:
        """Per part with its ABOVE_BED_LAYERS readings after the buffer: their median ILT less
        the powder beside it [K] (what :meth:`off_part` judges)."""
        return {p: float(np.median(v)) for p, v in self._first_after.items() if len(v) >= ABOVE_BED_LAYERS}

    def state(self) -> dict:
        """What the off-part check has decided on so far (JSON), for :meth:`restore`."""
        return {"first_after": self._first_after, "said": sorted(self._off_part_said)}

    def restore(self, state: dict | None) -> None:
        if state:
            self._first_after.update({p: list(v) for p, v in state["first_after"].items()})
            self._off_part_said = set(state["said"])

    def off_part(self) -> list[str]:
        """A warning for each part that, once it has ABOVE_BED_LAYERS readings after the buffer,
        reads no warmer than the powder beside it (each part judged once a run)."""
        out = []
        for part, median in self.above_bed_k().items():
            if part not in self._off_part_said:
                self._off_part_said.add(part)
                if median < ABOVE_BED_MIN_K:
                    out.append(f"camera: part {part} reads no warmer than the powder bed around it (its ILT "
                               f"{median:+.0f} K from the powder beside it, median over {ABOVE_BED_LAYERS} layers after layer "
                               f"{self.ctx.buffer_layers}): its region of interest may not be on the part, and the "
                               "controller acts on powder; check the camera's geometry (camera.homography or "
                               "camera.fov_half_mm, docs/camera.md) against a frame")
        return out

    def read(self, snap: Snapshot, layer: int, request_s: float) -> dict[str, cam.Reading]:
        rois, unreadable = self.rois(max(layer, 1))
        out = cam.read_ilt(snap.frame, rois, self.calib, params=self.params, frame_time_s=snap.time_s,
                           request_time_s=request_s, dropped_why=snap.dropped_why) if rois else {}
        for p, why in unreadable.items():
            out[p] = cam.Reading(p, None, 0, 0, fault=cam.FEW_PIXELS, reason=why)
        if layer != self._bed_layer and any(r.ok for r in out.values()):
            self._bed_layer = layer
            for roi in rois:
                r = out[roi.part]
                # A finished part is read at its last section, under the powder of the layers since;
                # layer 1's reading is of the bare plate.
                building = 1 < layer <= self.ctx.n_layers[roi.part]
                others = [b for p, b in self._boxes.items() if p != roi.part]
                beside = cam.powder_beside_k(snap.frame, roi, others, self.calib, self.params) if r.ok and building else None
                first = self._first_after[roi.part]
                if beside is not None and layer > self.ctx.buffer_layers and len(first) < ABOVE_BED_LAYERS:
                    first.append(r.ilt_k - beside)
        return out


class StopRequested(Exception):
    """The run stops before the next layer; ``redo_layer``: the layer in progress was dropped
    (it is not in the journal) and is built again on resume; ``during``: where it was stopped
    ("dwell", or "exposure" while a virtual machine computed it)."""

    def __init__(self, redo_layer: int | None = None, during: str = "dwell"):
        super().__init__(redo_layer)
        self.redo_layer = redo_layer
        self.during = during


def _snap_and_read(machine, reader: Reader, layer: int, rec: LayerRecord, seq0: int,
                   cycle_s: float, interrupt: Callable[[], bool] = lambda: False) -> tuple[dict[str, float | None], int]:
    """One snapshot; on a fault, retry after a camera cycle, up to MAX_READ_RETRIES times (none
    after a stop request: ``interrupt``, so that a camera that times out does not hold a stop up).

    Returns the reading per part (None where every try failed) and the next sequence number.
    """
    values: dict[str, float | None] = {p: None for p in reader.ctx.parts}
    seq = seq0
    for attempt in range(1 + MAX_READ_RETRIES):
        if attempt and (interrupt() or not machine.hold(cycle_s, interrupt)):
            break
        request = machine.now_s()
        snap = machine.snapshot()
        readings = reader.read(snap, layer, request)
        for part, r in readings.items():
            rec.snapshots.append((seq, part, snap.time_s, r.ilt_k, r.fault or ""))
            if r.ok and values[part] is None:
                values[part] = r.ilt_k
        seq += 1
        missing = [p for p, v in values.items() if v is None and p not in reader.rois(max(layer, 1))[1]]
        if not missing:
            return values, seq
        rec.camera_fault = "; ".join(f"{p}: {readings[p].reason}" for p in missing)
        rec.warn(snap.time_s, f"camera: {rec.camera_fault} (try {attempt + 1} of {1 + MAX_READ_RETRIES})")
    return values, seq


def _readings(rec: LayerRecord, parts: list[str]) -> dict[str, tuple[list[float], list[float]]]:
    """The layer's camera readings after its recoat, per part, in order: (times [s], ILT [K]),
    faulted or empty readings left out."""
    out: dict[str, tuple[list[float], list[float]]] = {p: ([], []) for p in parts}
    for _, part, t, ilt, fault in sorted(rec.snapshots, key=lambda s: s[0]):
        if part in out and ilt is not None and not fault:
            out[part][0].append(float(t))
            out[part][1].append(float(ilt))
    return out


def run_layers(machine, policy: Policy, journal: Journal, ctx: RunContext, reader: Reader, first_layer: int,
               pending_ilt: dict[str, float | None], progress: Callable[[dict], None] = lambda info: None,
               stop_flag: Callable[[], bool] = lambda: False,
               interrupt: Callable[[], bool] = lambda: False,
               loss: CameraLoss | None = None) -> dict[str, float | None]:
    """Run plate layers first_layer..end; returns the ILT after the last layer.

    ``stop_flag`` is asked before every layer. ``interrupt`` (a stop request: Ctrl-C, SIGTERM) is
    also asked between the snapshot cycles of a dwell and while a hold lasts, so that a dwell of
    minutes does not keep a stopped run going. An interrupted dwell ends the run at once, with
    the journal as a stop between layers leaves it: on a machine that the journal's state
    restores (the virtual one) the layer in progress is dropped and built again on resume, as
    after a kill, so that the resumed build equals an uninterrupted one; a machine that resumes
    by layer number (a real one) has built the layer, which is committed with the dwell it had.

    ``loss`` counts the layers in a row the camera read nothing and acts on it (planner.runtime.blind):
    the plan's decisions while the camera is lost, or CameraLost after the layer is committed.
    """
    loss = loss if loss is not None else CameraLoss(limit=10**9)
    n_plate = max(ctx.n_layers.values())
    ilt = dict(pending_ilt)
    redo_interrupted = machine.capabilities().resumes_from_state
    for k in range(first_layer, n_plate + 1):
        if stop_flag():
            raise StopRequested()
        active = [p for p in ctx.parts if k <= ctx.n_layers[p]]
        rec = LayerRecord(layer=k, mode="", t_start_s=machine.now_s())
        decision, power = _expose(machine, policy, loss, ctx, k, active, ilt, rec, interrupt)
        # Right after the recoat: the pre-dwell temperature.
        pre, seq = _snap_and_read(machine, reader, k, rec, 0, ctx.snapshot_s, interrupt)
        dwell = _Dwell(last=dict(pre), seq=seq, start_s=machine.now_s(),
                       needed={p: 1 for p in active if pre.get(p) is not None and pre[p] <= ctx.t_ref_k[p]})
        # Nothing follows the last layer: a dwell there would only add to the build's time.
        if k < n_plate and decision.wait_for_t_ref:
            _cooling_dwell(machine, reader, ctx, k, rec, decision, active, dwell, interrupt)
        elif k < n_plate and decision.idt_s > 0:
            _fixed_dwell(machine, reader, ctx, k, rec, decision.idt_s, dwell, interrupt)
        if dwell.cut and redo_interrupted:
            raise StopRequested(redo_layer=k)
        if dwell.cut:
            rec.warn(machine.now_s(), f"dwell cut short by a stop request after {machine.now_s() - dwell.start_s:.1f} s")
        _record(machine, policy, ctx, k, rec, decision, active, power, ilt, pre, dwell)
        for msg in reader.off_part():
            rec.warn(rec.t_end_s, msg)
        ilt = {p: dwell.last.get(p) for p in ctx.parts}
        lost = loss.after_layer(k, rec, [p for p in active if p not in reader.rois(k)[1]])
        journal.commit_layer(rec, machine.state(), {"policy": policy.state(), "pending_ilt": ilt, **loss.state(),
                                                    "camera_check": reader.state()})
        progress({"layer": k, "layers": n_plate, "parts": rec.parts, "idt_s": rec.idt_s, "time_s": rec.t_end_s,
                  "mode": rec.mode, "warnings": [m for _, lvl, m in rec.events if lvl == "warning"]})
        if lost:
            raise CameraLost(lost)
        if dwell.cut:
            raise StopRequested()
    return ilt


def _expose(machine, policy: Policy, loss: CameraLoss, ctx: RunContext, k: int, active: list[str], ilt: dict,
            rec: LayerRecord, interrupt) -> tuple[Decision, dict[str, float]]:
    """The policy's decision for layer k (the camera-loss rule applied), its powers set, the
    layer exposed and recoated; returns the decision and the powers [W] per part."""
    decision = loss.decide(k, policy.decide(k, {p: ilt.get(p) for p in active}))
    power = {p: float(decision.power_w[p]) for p in ctx.parts}
    for p, v in power.items():
        if not math.isfinite(v) or not (ctx.power_min_w - 1e-9 <= v <= ctx.power_max_w + 1e-9):
            raise PlannerError(f"run: policy asked {v} W for {p} at layer {k}, outside the window")
    pause = machine.set_power(power)
    rec.power_changed = pause > 0
    try:
        done = machine.run_layer(interrupt)
    except LayerInterrupted:
        # the layer was being computed (a virtual machine): dropped, built again on resume
        raise StopRequested(redo_layer=k, during="exposure") from None
    rec.t_start_s, rec.t_exposed_s, rec.t_recoated_s = done.t_start_s, done.t_exposed_s, done.t_recoated_s
    return decision, power


@dataclass
class _Dwell:
    """A layer's dwell as it goes: the last reading per part, the frames taken (N_l: snapshots,
    and per part the snapshots until it was at or below its T_ref, ``needed``: on a plate the
    wait is shared, but each part's switch back to heating depends on its own need), the
    snapshot sequence number, when it began [s], and whether a stop request cut it."""

    last: dict
    seq: int
    start_s: float
    needed: dict
    snapshots: int = 1
    cut: bool = False

    def read(self, machine, reader: Reader, k: int, rec: LayerRecord, cycle: float, interrupt) -> dict:
        got, self.seq = _snap_and_read(machine, reader, k, rec, self.seq, cycle, interrupt)
        self.snapshots += 1
        return got


def _cooling_dwell(machine, reader: Reader, ctx: RunContext, k: int, rec: LayerRecord, decision: Decision,
                   active: list[str], dw: _Dwell, interrupt) -> None:
    """Cooling mode (Algorithm 1): a snapshot every cycle until every cooling part is at or below
    its T_ref, at most machine.max_idt_s; the plan's dwell where the camera cannot tell."""
    cycle = ctx.snapshot_s
    cooling = [p for p in active if decision.mode.get(p) == COOLING]
    while any(dw.last.get(p) is None or dw.last[p] > ctx.t_ref_k[p] for p in cooling):
        if machine.now_s() - dw.start_s + cycle > ctx.max_idt_s + 1e-9:
            rec.warn(machine.now_s(), f"dwell capped at machine.max_idt_s = {ctx.max_idt_s:g} s")
            return
        if any(dw.last.get(p) is None for p in cooling):
            rest = min(max(decision.expected_idt_s - (machine.now_s() - dw.start_s), 0.0), ctx.max_idt_s)
            rec.warn(machine.now_s(), f"camera fault while cooling: falling back to the plan's dwell "
                                      f"({rest:.1f} s more)")
            for p in cooling:
                decision.fallback[p] = True
            if not machine.hold(rest, interrupt):
                dw.cut = True
                return
            dw.last.update(dw.read(machine, reader, k, rec, cycle, interrupt))
            return
        if not machine.hold(cycle, interrupt):
            dw.cut = True
            return
        dw.last.update(dw.read(machine, reader, k, rec, cycle, interrupt))
        for p in active:
            if p not in dw.needed and dw.last.get(p) is not None and dw.last[p] <= ctx.t_ref_k[p]:
                dw.needed[p] = dw.snapshots


def _fixed_dwell(machine, reader: Reader, ctx: RunContext, k: int, rec: LayerRecord, idt_s: float, dw: _Dwell,
                 interrupt) -> None:
    """A fixed dwell: hold it, then the frame at its end is the next layer's ILT."""
    if not machine.hold(idt_s, interrupt):
        dw.cut = True
        return
    got = dw.read(machine, reader, k, rec, ctx.snapshot_s, interrupt)
    dw.last.update({p: v for p, v in got.items() if v is not None})


def _record(machine, policy: Policy, ctx: RunContext, k: int, rec: LayerRecord, decision: Decision,
            active: list[str], power: dict, ilt: dict, pre: dict, dw: _Dwell) -> None:
    """The layer's record (dwell, mode, each part's power, readings and energy, the policy's
    own record and warnings), and the policy told what the layer did."""
    for note in decision.notes:
        rec.warn(rec.t_start_s, note)
    rec.idt_s = max(machine.now_s() - dw.start_s, 0.0)
    rec.t_end_s = machine.now_s()
    message = policy.warn_dwell(k, rec.idt_s) if decision.wait_for_t_ref else None
    if message:
        rec.warn(rec.t_end_s, message)
    modes = {decision.mode.get(p, policy.name) for p in active}
    rec.mode = modes.pop() if len(modes) == 1 else MIXED
    for p in active:
        te = float(ctx.exposure_s[p][k - 1])
        rec.parts[p] = {
            "power_w": power[p], "ilt_k": ilt.get(p), "pre_idt_k": pre.get(p), "exposure_s": te,
            "energy_j": power[p] * te + float(ctx.support_energy_j[p][k - 1]),
            "mode": decision.mode.get(p, policy.name), "fallback": decision.fallback.get(p, False),
        }
    policy.observe_curve(k, _readings(rec, active))
    policy.observe(k, decision, {p: dw.needed.get(p, dw.snapshots) for p in active})
    rec.policy = decision.record


class GracefulStop:
    """Ctrl-C (SIGINT) or SIGTERM asks the loop to stop: after the current layer, or at once
    in a dwell (see run_layers)."""

    def __init__(self):
        self.requested = False
        self.signum: int | None = None  # what asked: signal.SIGINT or signal.SIGTERM
        self._old = {}

    def __enter__(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread (tests)
                pass
        return self

    def _handle(self, signum, frame):
        if self.requested:  # a second Ctrl-C: stop now
            raise KeyboardInterrupt
        self.requested = True
        self.signum = signum

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)
        return False

    def __call__(self) -> bool:
        return self.requested
