"use strict";
// The model page: a slider per joint; each change asks the server for the prediction and its
// parts. One request is in flight at a time and only the latest state is sent after it, so a
// dragged slider never queues stale requests.

const fmt = (v) => `${v.toFixed(1)}°`;
let info = null;
let testIndex = null;
let renders = 0;

function figure(src, caption, small) {
  const f = document.createElement("figure");
  const img = document.createElement("img");
  img.className = small ? "px small" : "px";
  img.src = src;
  img.alt = caption;
  const c = document.createElement("figcaption");
  c.textContent = caption;
  f.append(img, c);
  return f;
}

function sliders() {
  return [...document.querySelectorAll("input.joint")];
}

function buildSliders() {
  const box = $("sliders");
  info.joints.forEach((joint, i) => {
    const label = document.createElement("label");
    label.className = "joint";
    const name = document.createElement("span");
    name.className = "name";
    name.textContent = joint.name;
    name.title = joint.name;
    const input = document.createElement("input");
    input.type = "range";
    input.className = "joint";
    input.id = `joint-${i}`;
    input.min = joint.low_deg;
    input.max = joint.high_deg;
    input.step = Math.max((joint.high_deg - joint.low_deg) / 400, 0.01);
    input.value = joint.value_deg;
    input.setAttribute("aria-label", joint.name);
    const value = document.createElement("span");
    value.className = "value";
    value.id = `value-${i}`;
    value.textContent = fmt(joint.value_deg);
    input.addEventListener("input", () => {
      value.textContent = fmt(Number(input.value));
      clearTest();
      render();
    });
    label.append(name, input, value);
    box.append(label);
  });
}

function clearTest() {
  testIndex = null;
  $("truth-figure").hidden = true;
  $("error-figure").hidden = true;
  $("test-note").textContent = "";
}

function showReferences(out) {
  const box = $("references");
  box.replaceChildren();
  out.references.forEach((ref, j) => {
    const row = document.createElement("div");
    row.className = "reference";
    const about = document.createElement("div");
    about.className = "about";
    about.textContent = `reference ${j + 1}: frame ${ref.index}, trajectory ${ref.trajectory}, ` +
      `state (${ref.state_deg.map(fmt).join(", ")})`;
    row.append(about, figure(ref.image, "reference image", true));
    if (ref.warped) row.append(figure(ref.warped, "warped by its flow", true));
    if (ref.flow) row.append(figure(ref.flow, `flow (full colour: ${ref.flow_full_px.toFixed(1)} px)`, true));
    if (ref.weight) row.append(figure(ref.weight, "blend weight (0 to 1)", true));
    box.append(row);
  });
  $("references-section").hidden = out.references.length === 0;
}

function show(out, roundTrip) {
  $("prediction").src = out.image;
  out.state_deg.forEach((v, i) => { $(`value-${i}`).textContent = fmt(v); });
  showReferences(out);
  $("painted-figure").hidden = !out.painted;
  if (out.painted) {
    $("painted").src = out.painted.image;
    $("painted-weight").src = out.painted.weight;
  }
  $("occlusion-figure").hidden = !out.occlusion;
  if (out.occlusion) {
    $("occlusion").src = out.occlusion.map;
    $("occlusion-caption").textContent = `occlusion towards reference 1: flow round-trip error (0 to ` +
      `${info.occlusion_top_px} px) where the flow moves pixels (grey: still); ` +
      `${(100 * out.occlusion.hidden_share).toFixed(1)}% of the moving pixels hidden (> ${info.occluded_px} px)`;
  }
  if (out.truth) {
    $("truth").src = out.truth;
    $("error").src = out.error;
    $("error-caption").textContent = `|error| (0 to ${info.error_top}); mean L1 ${out.mean_l1.toFixed(4)}`;
    $("truth-figure").hidden = false;
    $("error-figure").hidden = false;
  }
  $("server-ms").textContent = out.server_ms.toFixed(1);
  $("round-trip").textContent = roundTrip.toFixed(0);
  $("status").textContent = "";
  renders += 1;
  document.body.dataset.renders = String(renders);
}

const render = latestOnly(async () => {
  let url = "api/render?x=" + sliders().map((s) => Number(s.value).toFixed(4)).join(",") + cameraQuery();
  if (testIndex !== null) url += `&test=${testIndex}`;
  const started = performance.now();
  const out = await getJSON(url);
  show(out, performance.now() - started);
});

async function randomTest() {
  let out;
  try {
    out = await getJSON("api/test?" + cameraQuery().slice(1));
  } catch (err) {
    showError(err);
    return;
  }
  sliders().forEach((s, i) => { s.value = out.state_deg[i]; });
  testIndex = out.index;
  $("truth-caption").textContent = `true image (test frame ${out.index})`;
  $("test-note").textContent = `test frame ${out.index}`;
  await render();
}

async function start() {
  info = await getJSON("api/info");
  $("description").textContent = info.description;
  $("model-name").textContent = info.model;
  $("size").textContent = info.image_size;
  $("wheel").src = info.wheel;
  $("wheel-note").hidden = !info.flow;
  buildSliders();
  cameraPicker(info.cameras, () => { clearTest(); render(); });
  if (info.test_frames > 0) {
    $("random").hidden = false;
    $("random").addEventListener("click", randomTest);
  }
  sliders()[0]?.focus();
  await render();
}

start().catch(showError);
