"use strict";
// What both pages share.

const $ = (id) => document.getElementById(id);

function showError(err) {
  $("status").textContent = `error: ${err.message}`;
  $("status").className = "error";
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
