"use strict";
// What both pages share.

const $ = (id) => document.getElementById(id);

function showError(err) {
  $("status").textContent = `error: ${err.message}`;
  $("status").className = "error";
}

// The camera picker of a target of several cameras (hidden for one): its choice as a query
// parameter, and `changed` called on each new choice.
function cameraPicker(cameras, changed) {
  $("camera-choice").hidden = cameras.length < 2;
  cameras.forEach((name) => $("camera").append(new Option(name, name)));
  $("camera").addEventListener("change", changed);
}

function cameraQuery() {
  const choice = $("camera").value;
  return choice ? `&camera=${encodeURIComponent(choice)}` : "";
}

async function getJSON(url) {
  const response = await fetch(url);
  const out = await response.json();
  if (!response.ok) throw new Error(out.error);
  return out;
}

// `step` (async) wrapped so that one runs at a time: a call while one runs makes it run once
// more afterwards, with the page's state by then, so fast input never queues stale requests.
function latestOnly(step) {
  let running = false;
  let again = false;
  return async function run() {
    if (running) {
      again = true;
      return;
    }
    running = true;
    try {
      do {
        again = false;
        await step();
      } while (again);
    } catch (err) {
      showError(err);
    } finally {
      running = false;
    }
  };
}
