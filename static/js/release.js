// A release being built: the page follows its build through the release's API (every 1.5 s)
// and opens the published release, with its files, once the build has finished.
const panel = document.getElementById("build-state");
const api = panel?.dataset.api;
const status = document.getElementById("build-status");
const progress = document.getElementById("build-progress");
const bar = document.getElementById("build-bar");

function show(r) {
  panel.dataset.state = r.state;
  status.textContent = r.state;
  if (r.state === "building") {
    const p = r.progress;
    progress.textContent = p && p.total > 0 ? `${p.stage}: ${p.done} of ${p.total}` : "starting";
    if (p && p.total > 0) {
      bar.max = p.total;
      bar.value = p.done;
    }
  } else if (r.state === "failed") {
    progress.textContent = r.error ?? "the build failed";
    bar.hidden = true;
  }
}

async function poll() {
  try {
    const res = await fetch(api, { headers: { Accept: "application/json" }, credentials: "same-origin" });
    if (res.ok) {
      const r = await res.json();
      if (r.state === "published") {
        window.location.reload();
        return;
      }
      show(r);
      if (r.state === "failed") return;
    }
  } catch {
    // A dropped request is tried again on the next tick.
  }
  setTimeout(poll, 1500);
}

if (api && panel.dataset.state === "building") setTimeout(poll, 1500);
