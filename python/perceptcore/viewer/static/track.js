"use strict";
// The tracking page: the footage with a scrubber and play/pause, the prediction at the estimate
// and the residual (and, for a robust track, what its image update ignored and the pixel weights),
// and each joint's estimate over time with its +-2 sigma band and the truth, with a cursor at the
// scrubber's frame.

const SVG = "http://www.w3.org/2000/svg";
const WIDTH = 760;
const HEIGHT = 110;
const LEFT = 48;
let info = null;
let timer = null;
const cursors = [];

function svg(tag, attributes) {
  const node = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attributes)) node.setAttribute(k, v);
  return node;
}

function xOf(t) {
  const t0 = info.times[0];
  const t1 = info.times[info.times.length - 1];
  return LEFT + (WIDTH - LEFT - 8) * (t1 > t0 ? (t - t0) / (t1 - t0) : 0);
}

function segments(values) {
  // Runs of known values (the truth is null where it is not known).
  const runs = [];
  let run = [];
  values.forEach((v, i) => {
    if (v === null) {
      if (run.length) runs.push(run);
      run = [];
    } else {
      run.push([info.times[i], v]);
    }
  });
  if (run.length) runs.push(run);
  return runs;
}

function plot(j) {
  const mean = info.mean_deg[j];
  const std = info.std_deg[j];
  const truth = info.truth_deg ? info.truth_deg[j] : null;
  const known = [...mean.map((m, i) => m + 2 * std[i]), ...mean.map((m, i) => m - 2 * std[i])];
  if (truth) known.push(...truth.filter((v) => v !== null));
  let lo = Math.min(...known);
  let hi = Math.max(...known);
  if (hi - lo < 1e-6) { lo -= 1; hi += 1; }
  const yOf = (v) => 6 + (HEIGHT - 20) * (hi - v) / (hi - lo);
  const root = svg("svg", { width: WIDTH, height: HEIGHT, class: "joint-plot", "data-joint": info.joints[j] });
  const upper = mean.map((m, i) => `${xOf(info.times[i])},${yOf(m + 2 * std[i])}`);
  const lower = mean.map((m, i) => `${xOf(info.times[i])},${yOf(m - 2 * std[i])}`).reverse();
  root.append(svg("polygon", { class: "band", points: [...upper, ...lower].join(" ") }));
  if (truth) {
    for (const run of segments(truth)) {
      root.append(svg("polyline", { class: "truth", points: run.map(([t, v]) => `${xOf(t)},${yOf(v)}`).join(" ") }));
    }
  }
  root.append(svg("polyline", { class: "mean", points: mean.map((m, i) => `${xOf(info.times[i])},${yOf(m)}`).join(" ") }));
  const name = svg("text", { x: 4, y: 14 });
  const rmse = info.rmse_deg ? ` (RMSE ${info.rmse_deg[info.joints[j]].toFixed(2)}°)` : "";
  name.textContent = info.joints[j] + rmse;
  const top = svg("text", { x: 4, y: 28 });
  top.textContent = hi.toFixed(1);
  const bottom = svg("text", { x: 4, y: HEIGHT - 14 });
  bottom.textContent = lo.toFixed(1);
  const cursor = svg("line", { class: "cursor", x1: xOf(info.times[0]), x2: xOf(info.times[0]), y1: 4, y2: HEIGHT - 12 });
  cursors.push(cursor);
  root.append(name, top, bottom, cursor);
  return root;
}

function moveCursor(i) {
  const x = xOf(info.times[i]);
  for (const c of cursors) {
    c.setAttribute("x1", x);
    c.setAttribute("x2", x);
  }
  const estimate = info.mean_deg.map((m) => m[i].toFixed(1)).join(", ");
  $("time").textContent = `frame ${i} of 0-${info.frames - 1}, ${info.times[i].toFixed(2)} s: (${estimate})°`;
}

const showFrame = latestOnly(async () => {
  const i = Number($("scrubber").value);
  moveCursor(i);
  const out = info.video || info.outliers ? await getJSON(`api/frame?i=${i}${cameraQuery()}`) : null;
  if (info.video) {
    $("footage").src = out.footage;
    $("prediction").src = out.prediction;
    $("residual").src = out.residual;
  }
  if (info.outliers) {
    $("outliers").src = out.outliers;
    $("weights").src = out.weights;
  }
  document.body.dataset.frame = String(i);
});

function play() {
  if (timer !== null) {
    clearInterval(timer);
    timer = null;
    $("play").textContent = "Play";
    return;
  }
  const steps = info.times.slice(1).map((t, i) => t - info.times[i]).filter((d) => d > 0).sort((a, b) => a - b);
  const dt = steps.length ? steps[Math.floor(steps.length / 2)] : 1 / 30;
  const scrubber = $("scrubber");
  if (Number(scrubber.value) >= info.frames - 1) scrubber.value = 0;
  $("play").textContent = "Pause";
  timer = setInterval(() => {
    const next = Number(scrubber.value) + 1;
    if (next >= info.frames) {
      play();
      return;
    }
    scrubber.value = next;
    showFrame();
  }, Math.max(1000 * dt, 15));
}

async function start() {
  info = await getJSON("api/info");
  $("description").textContent = info.description;
  $("summary").textContent = `${info.frames} frames, ${info.method}; ${info.model || ""}`;
  $("scrubber").max = info.frames - 1;
  $("video-panels").hidden = !info.video;
  $("no-video").hidden = info.video;
  $("outlier-panels").hidden = !info.outliers;
  cameraPicker(info.cameras, showFrame);
  const plots = $("plots");
  info.joints.forEach((_, j) => plots.append(plot(j)));
  $("scrubber").addEventListener("input", showFrame);
  $("play").addEventListener("click", play);
  await showFrame();
}

start().catch(showError);
