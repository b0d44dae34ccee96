"""``perceptcore view``'s answer to a slider move: server time and end-to-end HTTP time.

A model page's render (:meth:`perceptcore.viewer.ModelTarget.render`: the prediction, for
k-NN-FLOW the k references with their flows, warped images and blend weights, the painted image
and the occlusion map, each PNG-encoded) at random states in the joint ranges, timed on the
server and through HTTP from a client (the viewer's server on a local port, one request at a
time, as a dragged slider sends them). The anchor is the bare prediction of one state
(``forward.predict``); the ratio is what the page's extra panels cost. Needs a trained model:
a forward-model run folder or a model file.

    python bench/view_render.py RUN_OR_MODEL [--states 200]
"""

from __future__ import annotations

import argparse
import json
import statistics
import threading
import time
import urllib.request

import numpy as np
import torch

from perceptcore.training.loop import cpu_name
from perceptcore.viewer import ViewerServer, open_target


def _ms(samples: list[float]) -> tuple[float, float]:
    return statistics.median(samples), float(np.percentile(samples, 95))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("target", help="a forward-model run folder or a model file")
    p.add_argument("--states", type=int, default=200)
    p.add_argument("--json", help="also write the figures here")
    args = p.parse_args()
    target = open_target(args.target)
    target.warm_up()
    rng = np.random.default_rng(0)
    states = np.degrees(rng.uniform(target.low, target.high, (args.states, len(target.low))))
    bare, server, http = [], [], []
    for state in states:
        x = torch.from_numpy(np.radians(state)).float().view(1, -1)
        t0 = time.perf_counter()
        target.forward.predict(x)
        bare.append(1000 * (time.perf_counter() - t0))
        server.append(target.render(state.tolist())["server_ms"])
    viewer = ViewerServer(port=0)
    viewer.show(target)
    thread = threading.Thread(target=viewer.serve_forever, daemon=True)
    thread.start()
    try:
        for state in states:
            url = viewer.url + "api/render?x=" + ",".join(f"{v:.4f}" for v in state)
            t0 = time.perf_counter()
            with urllib.request.urlopen(url) as answer:
                json.loads(answer.read())
            http.append(1000 * (time.perf_counter() - t0))
    finally:
        viewer.shutdown()
        viewer.server_close()
    rows = {"bare prediction (anchor)": _ms(bare), "server time": _ms(server), "HTTP round trip": _ms(http)}
    anchor = rows["bare prediction (anchor)"][0]
    info = target.info()
    print(f"{info['model']} at {info['image_size']} px, k = {info['k']}, {args.states} states, {cpu_name()}\n")
    print("| what | median (ms) | 95th percentile (ms) | median / anchor |\n|---|---:|---:|---:|")
    for name, (median, p95) in rows.items():
        print(f"| {name} | {median:.1f} | {p95:.1f} | {median / anchor:.1f}x |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"model": info["model"], "size": info["image_size"], "cpu": cpu_name(), "ms": rows}, f, indent=2)


if __name__ == "__main__":
    main()
