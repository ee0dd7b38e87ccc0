"""A minimal machine bridge written from docs/machine-protocol.md and docs/camera.md alone
(issue 17 item 3): a real-clock-free simulated machine without state, whose part cools during
holds and warms with power. It renders each frame through the planner's configured camera at
the plate positions layers.json records, and appends what it rendered to TRUTH (JSON lines).

    python doc_bridge.py WORK FRAMES TRUTH [FAULT:LAYER]

FAULT (tests/test_machine_faults.py) breaks the protocol at that layer's run_layer (nan,
wrong-id, garbage, truncated, stdout-log, die), set_power (refuse-power) or the snapshots after
it (future-frame). Every request's op is appended to TRUTH.ops.
"""

import csv
import json
import os
import subprocess
import sys

import numpy as np

from planner.runtime.camera import CameraParams, calibration, camera_homography, px_to_mm

work, frames, truth_path = sys.argv[1:4]
fault, fault_layer = (sys.argv[4].split(":") + ["0"])[:2] if len(sys.argv) > 4 else ("", "0")
fault_layer = int(fault_layer)
ops_log = open(truth_path + ".ops", "a")
config = json.loads(subprocess.run([sys.executable, "-m", "planner", "config", "show", "--json", "--work", work],
                                   capture_output=True, text=True, check=True).stdout)["config"]
cam = CameraParams(**config["camera"])
hom, cal = camera_homography(cam), calibration(cam, "powder")
inputs = json.load(open(os.path.join(work, "layers.json")))["inputs"]
n_layers = {}
with open(os.path.join(work, "layers.csv")) as fh:
    for row in csv.DictReader(fh):
        n_layers[row["part"]] = n_layers.get(row["part"], 0) + 1
parts = [e["part"] for e in inputs]
# Plate position of every pixel centre (docs/camera.md: pixel (i, j) is frame[i, j], centre (u, v) = (j, i)).
v, u = np.mgrid[0:cam.height_px, 0:cam.width_px]
xy = px_to_mm(hom, np.column_stack([u.ravel(), v.ravel()]).astype(float)).reshape(cam.height_px, cam.width_px, 2)
masks = {}
for e in inputs:  # each part's box on the plate, bounds_mm [min, max] corners
    (x0, y0, _), (x1, y1, _) = e["bounds_mm"]
    masks[e["part"]] = (xy[..., 0] >= x0) & (xy[..., 0] <= x1) & (xy[..., 1] >= y0) & (xy[..., 1] <= y1)
POWDER_K = 450.0
last = max(n_layers.values())
status, layer, t, seq, power, shots = "idle", 1, 0.0, 0, {p: 150.0 for p in parts}, 0
temp = {p: 500.0 for p in parts}
truth = open(truth_path, "a")


def reply(req, **fields):
    print(json.dumps({"id": req["id"], "ok": True, "time_s": t, **fields}), flush=True)


def error(req, code, message):
    print(json.dumps({"id": req["id"], "ok": False, "error": {"code": code, "message": message}}), flush=True)


for line in sys.stdin:
    req = json.loads(line)
    op = req.get("op")
    ops_log.write(f"{op}\n")
    ops_log.flush()
    if op == "set_power" and fault == "refuse-power" and layer == fault_layer:
        error(req, "machine_fault", "laser interlock open")
        continue
    if op == "run_layer" and layer == fault_layer and fault in ("nan", "wrong-id", "garbage", "truncated",
                                                                 "stdout-log", "die"):
        if fault == "die":
            sys.exit(3)
        if fault == "nan":
            print(json.dumps({"id": req["id"], "ok": True, "time_s": float("nan"), "layer": layer}), flush=True)
        elif fault == "wrong-id":
            print(json.dumps({"id": req["id"] + 7, "ok": True, "time_s": t}), flush=True)
        elif fault == "garbage":
            print("Welcome to the printer!", flush=True)
        elif fault == "truncated":
            sys.stdout.write('{"id": %d, "ok": tr' % req["id"])
            sys.stdout.flush()
            sys.exit(0)
        elif fault == "stdout-log":
            print("layer started", flush=True)
        continue
    if op == "hello":
        caps = {"parts": [{"id": p, "layers": n_layers[p]} for p in parts], "bounds": {"power_w": [140.0, 200.0]},
                "clock": "simulated", "state": False,
                "frame": {"formats": ["npy"], "shape": [cam.height_px, cam.width_px], "dtype": "float32",
                          "unit": "K, radiant"}}
        print(json.dumps({"id": req["id"], "ok": True, "protocol": req["protocol"], "machine": "doc-bridge",
                          "capabilities": caps}), flush=True)
    elif op == "start":
        layer, status = req["resume_from_layer"] or 1, "paused"
        reply(req, layer=layer, status=status)
    elif op == "set_power":
        if status != "paused":
            error(req, "bad_state", f"set_power when {status}")
        elif req["layer"] != layer:
            error(req, "layer_mismatch", f"next layer is {layer}")
        else:
            pause = 2.0 if any(req["power_w"][p] != power[p] for p in parts) else 0.0
            power.update(req["power_w"])
            t += pause
            reply(req, pause_s=pause)
    elif op == "run_layer":
        if status != "paused" or req["layer"] != layer:
            error(req, "bad_state" if status != "paused" else "layer_mismatch", f"{status}, next layer {layer}")
            continue
        t0 = t
        t += 4.0 + 10.5
        for p in parts:
            if layer <= n_layers[p]:
                temp[p] = 860.0 + 0.1 * layer + 0.5 * (power[p] - 150.0)
        status = "finished" if layer == last else "paused"
        reply(req, layer=layer, t_start_s=t0, t_exposed_s=t0 + 4.0, t_recoated_s=t, status=status)
        layer, seq = layer + 1, 0
    elif op == "hold":
        if status != "paused":  # the state table: hold only between layers
            error(req, "bad_state", f"hold when {status}")
            continue
        t += req["seconds"]
        for p in parts:
            temp[p] = max(temp[p] - 3.0 * req["seconds"], 700.0)
        reply(req, held_s=req["seconds"])
    elif op == "snapshot":
        if status not in ("idle", "paused", "finished"):
            error(req, "bad_state", f"snapshot when {status}")
            continue
        frame = np.full((cam.height_px, cam.width_px), cal.radiant_k(POWDER_K), np.float32)
        for p in parts:
            frame[masks[p]] = cal.radiant_k(temp[p])
        os.makedirs(frames, exist_ok=True)
        path = os.path.join(frames, f"frame-{shots:06d}.npy")
        np.save(path + ".tmp.npy", frame)
        os.replace(path + ".tmp.npy", path)
        truth.write(json.dumps({"layer": layer - 1, "seq": seq, "temp_k": temp, "time_s": t}) + "\n")
        truth.flush()
        stamp = t + 100.0 if fault == "future-frame" and layer - 1 == fault_layer else t
        reply(req, frame=path, frame_time_s=stamp, seq=seq)
        seq, shots = seq + 1, shots + 1
    elif op == "ping":
        reply(req, status=status, layer=layer)
    elif op == "stop":
        status = "stopped"
        reply(req, status=status)
    else:
        error(req, "unknown_op", str(op))
