"""The virtual machine in process: the build simulation behind the machine interface, with a
synthetic thermal camera and a real machine's latencies.

Per layer the run loop calls ``set_power`` (a pause of ``pause_s`` when a power changes, as
the paper's machine needs ~2 s to upload parameters and restart), ``run_layer`` (each part's
exposure in plate order, then the recoat), ``snapshot`` and ``hold`` (dwell, snapshot cycles).
Frames are rendered from the true surface temperatures through the camera model, so the run
loop must read them through ROIs and the calibration, as on a real machine.

Determinism: the camera noise of snapshot ``seq`` of layer ``k`` comes from a generator seeded
with (seed, k, seq) and a noise bank fixed at the start, so a resumed run draws the same
frames as an uninterrupted one.
"""

from __future__ import annotations

import json
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from planner.artefacts.layers import LayerTable
from planner.config.camera import CameraParams
from planner.config.virtual import VirtualParams
from planner.runtime.camera.radiometry import calibration
from planner.runtime.camera.homography import camera_homography
from planner.runtime.camera.roi import RoiError, roi_from_section
from planner.runtime.machines.base import Capabilities, LayerDone, LayerInterrupted, MachineError, Snapshot
from planner.runtime.virtual.camera import make_background, render_frame
from planner.runtime.virtual.frame_faults import FaultInjector
from planner.runtime.virtual.plate import Interrupted, PlateState, VirtualPlate


@dataclass(frozen=True)
class Latencies:
    pause_s: float = 2.0  # parameter upload and restart after a power change
    snapshot_s: float = 0.8  # one camera cycle
    recoat_s: float = 10.5


class VirtualMachine:
    def __init__(self, table: LayerTable, loops_by_layer: dict[str, list[list[np.ndarray]]], *,
                 params: VirtualParams | None = None, camera_params: CameraParams | None = None,
                 latencies: Latencies = Latencies(), seed: int = 0, power_min_w: float = 140.0,
                 power_max_w: float = 200.0, support_power_w: float = 150.0, order: list[str] | None = None,
                 faults: FaultInjector | None = None):
        self.table = table
        self.params = params or VirtualParams(recoat_s=latencies.recoat_s)
        self.plate = VirtualPlate(table, self.params, seed)
        self.seed = int(seed)
        self.latencies = latencies
        self.order = list(order or table.parts)
        self.loops = loops_by_layer
        self.camera_params = camera_params or CameraParams()
        self.homography = camera_homography(self.camera_params)
        self.calib = calibration(self.camera_params, "powder")
        self.background = make_background(self.homography, self.calib, self.camera_params)
        n = self.camera_params.width_px * self.camera_params.height_px
        bank_rng = np.random.default_rng([self.seed, 0x5EED])
        # Noise of noise_bank_frames frames, already scaled; a frame adds a window of it at an
        # offset drawn from (seed, layer, snapshot), so every frame is reproducible on its own.
        self._bank = bank_rng.standard_normal(n * (self.camera_params.noise_bank_frames + 1), dtype=np.float32)
        self._bank *= np.float32(self.camera_params.noise_k)
        self._bg_min = float(self.background.deviation_radiant_k.min())
        self._bg_max = float(self.background.deviation_radiant_k.max())
        self.faults = faults
        self.power_min_w, self.power_max_w = power_min_w, power_max_w
        self.support_power_w = support_power_w
        self._power: dict[str, float] | None = None
        self._layer = 0  # layers run
        self._seq = 0  # snapshots in this layer
        self._snap_count = 0  # snapshots in the build (fault injection index)
        self._rois: tuple = ()
        self._rois_layer = -1
        self.stopped = False

    # -- the interface -------------------------------------------------------------------------

    def capabilities(self) -> Capabilities:
        return Capabilities(tuple(self.table.parts), self.power_min_w, self.power_max_w,
                            {p: self.plate.n_layers(p) for p in self.table.parts}, name="virtual")

    def start_job(self, first_layer: int = 1) -> None:
        self.stopped = False

    def set_power(self, power_w: dict[str, float]) -> float:
        for part, p in power_w.items():
            if not (self.power_min_w - 1e-9 <= p <= self.power_max_w + 1e-9):
                raise MachineError(f"virtual machine: power {p:g} W for {part} outside its bounds "
                                   f"[{self.power_min_w:g}, {self.power_max_w:g}] W")
        changed = self._power is not None and any(abs(power_w[q] - self._power.get(q, np.nan)) > 1e-9 for q in power_w)
        self._power = dict(power_w)
        if changed and self.latencies.pause_s > 0:
            self.plate.wait(self.latencies.pause_s)
            return self.latencies.pause_s
        return 0.0

    @contextmanager
    def _watching(self, interrupt):
        """The plate asks ``interrupt`` while it is stepped inside the block; a stop it sees is
        LayerInterrupted."""
        self.plate.stop_check = interrupt
        try:
            yield
        except Interrupted:
            raise LayerInterrupted() from None
        finally:
            self.plate.stop_check = None

    def run_layer(self, interrupt=None) -> LayerDone:
        if self._power is None:
            raise MachineError("virtual machine: no power set before the layer")
        t0 = self.plate.time_s
        with self._watching(interrupt):
            for part in self.order:
                if self.plate.layers_done(part) < self.plate.n_layers(part):
                    self.plate.expose(part, float(self._power[part]), self.support_power_w)
            t1 = self.plate.time_s
            self.plate.recoat(self.latencies.recoat_s)
        self._layer += 1
        self._seq = 0
        return LayerDone(self._layer, t0, t1, self.plate.time_s)

    def hold(self, seconds: float, interrupt=None) -> bool:
        # Simulated: the dwell takes wall-clock time only to compute; a stop before or during it counts.
        if interrupt is not None and interrupt():
            return False
        if seconds > 0:
            try:
                with self._watching(interrupt):
                    self.plate.wait(float(seconds))
            except LayerInterrupted:
                return False
        return True

    def now_s(self) -> float:
        return self.plate.time_s

    def snapshot(self) -> Snapshot:
        """A frame of the plate now (the camera runs continuously; taking it costs no time)."""
        t = self.plate.time_s
        frame = self._render()
        index = self._snap_count
        self._snap_count += 1
        seq = self._seq
        self._seq += 1
        if self.faults is not None:
            frame, t = self.faults.apply(index, frame, t)
        return Snapshot(frame, t, seq)

    def state(self) -> bytes:
        head = json.dumps({"layer": self._layer, "snap_count": self._snap_count,
                           "power": self._power}).encode()
        return len(head).to_bytes(4, "little") + head + self.plate.state().to_bytes()

    def restore(self, state: bytes | None, layer: int) -> None:
        if state is None:
            raise MachineError("virtual machine: no state to resume from")
        n = int.from_bytes(state[:4], "little")
        head = json.loads(state[4:4 + n].decode())
        self.plate.restore(PlateState.from_bytes(state[4 + n:]))
        self._layer = int(head["layer"])
        self._snap_count = int(head["snap_count"])
        self._power = head["power"]
        self._seq = 0
        if self._layer != layer:
            raise MachineError(f"virtual machine: saved state is after layer {self._layer}, not {layer}")

    def stop(self) -> None:
        self.stopped = True

    def laser_off_confirmed(self) -> bool:
        return self.stopped

    def continue_clock(self, after_s: float) -> float:
        """Nothing to do: the restored state carries the clock on."""
        return 0.0

    # -- the camera ----------------------------------------------------------------------------

    def rois(self) -> tuple:
        """ROIs of the parts' current top sections (the layer last exposed)."""
        k = max(self._layer, 1)
        if self._rois_layer != k:
            rois = []
            for part in self.table.parts:
                loops = self.loops[part]
                try:
                    rois.append(roi_from_section(part, loops[min(k, len(loops)) - 1], self.homography, self.camera_params))
                except RoiError:
                    pass  # too small for the camera to resolve: it sees powder there
            self._rois = tuple(rois)
            self._rois_layer = k
        return self._rois

    def _render(self) -> np.ndarray:
        surface = self.plate.surface_k()
        powder = self.params.powder_far_temperature_k
        frame = render_frame(self.rois(), surface, powder, self.calib, None, noise_k=0.0,
                             background=self.background, params=self.camera_params)
        if self.camera_params.noise_k > 0:
            rng = np.random.default_rng([self.seed, self._layer, self._seq])
            n = frame.size
            start = int(rng.integers(0, self._bank.size - n + 1))
            frame.reshape(-1)[:] += self._bank[start:start + n]
            # Clip to the camera's range only where a value can reach it (10 sigma of noise):
            # a full-frame clip per snapshot would double the cost of a frame.
            temps = [self.calib.radiant_k(t) for t in surface.values()] + [self.calib.radiant_k(powder)]
            margin = 10 * self.camera_params.noise_k
            if max(temps) + self._bg_max + margin >= self.camera_params.range_max_k or \
                    min(temps) + self._bg_min - margin <= self.camera_params.range_min_k:
                np.clip(frame, np.float32(self.camera_params.range_min_k), np.float32(self.camera_params.range_max_k), out=frame)
        return frame
