// Live submission page: server-sent events push the submission's JSON after every change;
// the page fills in trial rows, aggregates and video buttons (all as text, never as HTML).
const facts = document.getElementById("submission");
const id = facts?.dataset.id;

function fmt(v, unit, digits = 1) {
  return v === null || v === undefined ? "—" : `${Number(v).toFixed(digits)} ${unit}`;
}

// Milliseconds with two significant digits below 10 ms, as `portal_web::fmt_ms` on the server.
function fmtMs(v) {
  if (v === null || v === undefined) return "—";
  const d = !(v > 0) || v >= 10 ? 1 : v >= 1 ? 2 : Math.min(6, Math.max(1, 1 - Math.floor(Math.log10(v))));
  return `${Number(v).toFixed(d)} ms`;
}

function pct(v) {
  return (100 * v).toFixed(1);
}

function statsCells(row, s) {
  row.querySelector(".res-trials").textContent = s.trials;
  row.querySelector(".res-reward").textContent =
    s.reward_mean === null ? "—" : `${s.reward_mean.toFixed(1)} ± ${s.reward_std.toFixed(1)} g`;
  row.querySelector(".res-success").textContent =
    s.success_rate === null ? "—" : `${pct(s.success_rate)} % (${s.successes}/${s.trials})`;
  row.querySelector(".res-ci").textContent =
    s.success_ci_low === null ? "—" : `${pct(s.success_ci_low)}–${pct(s.success_ci_high)} %`;
}

// What the player says about the trial it shows, as `portal_web::pages::trial_caption` does.
function caption(t) {
  const v = t.video;
  const outcome = t.success === null ? t.state : t.success ? "success" : "no success";
  const reward = t.reward_g === null ? "no reward" : `${t.reward_g.toFixed(1)} g`;
  const what = `Trial ${t.position + 1} · ${t.split} · ${t.target} · ${t.material} · ${t.location} · seed ${t.seed} — ${reward}, ${outcome}`;
  return v ? `${what}. H.264 · ${v.width}×${v.height} · ${v.fps} fps · ${v.duration_s.toFixed(1)} s · camera ${v.camera}` : what;
}

function videoCell(cell, t) {
  if (!t.video_url || cell.querySelector("button")) return;
  const b = document.createElement("button");
  b.type = "button";
  b.className = "link play";
  b.dataset.src = t.video_url;
  b.dataset.caption = caption(t);
  b.textContent = "play";
  cell.replaceChildren(b);
}

// The same words as the page's first rendering (`views::queue_line`), times in UTC as everywhere.
function queueLine(s) {
  if (s.queue_position === null) return "—";
  const ahead = `${s.queue_position} trials ahead`;
  if (s.estimated_start) return `${ahead}; next start about ${s.estimated_start.slice(0, 16).replace("T", " ")} UTC`;
  return s.queue_note ? `${ahead}; ${s.queue_note}` : ahead;
}

function apply(s) {
  const state = document.getElementById("submission-state");
  state.textContent = s.state;
  state.className = `status state-${s.state}`;
  // Once nothing is left to run, there is nothing to cancel.
  const cancel = document.querySelector("form[action$='/cancel']");
  if (cancel && !["validating", "queued", "running"].includes(s.state)) cancel.remove();
  document.getElementById("submission-queue").textContent = queueLine(s);
  if (s.offline) {
    document.getElementById("offline").textContent =
      `Offline metric (TOTO §6.4): ${s.offline.mse.toFixed(4)} rad² mean squared joint-action error on ${s.offline.episodes} held-out expert demonstrations (${s.offline.queries} policy queries).`;
  }
  const rows = document.querySelectorAll("#results tbody tr");
  [s.results.all, s.results.train, s.results.test].forEach((st, i) => rows[i] && statsCells(rows[i], st));
  for (const t of s.trials) {
    const row = document.querySelector(`tr[data-trial="${t.id}"]`);
    if (!row) continue;
    const cell = row.querySelector(".trial-state span");
    cell.textContent = t.state;
    cell.className = `status state-${t.state}`;
    const cause = row.querySelector(".trial-cause");
    cause.textContent = t.cause === null ? "—" : t.cause.replace("_", " ");
    cause.title = t.cause_detail || "";
    row.querySelector(".trial-reward").textContent = fmt(t.reward_g, "g");
    row.querySelector(".trial-success").textContent = t.success === null ? "—" : t.success ? "yes" : "no";
    row.querySelector(".trial-duration").textContent = t.duration_ms === null ? "—" : fmt(t.duration_ms / 1000, "s");
    row.querySelector(".trial-inference").textContent = fmtMs(t.inference_ms);
    row.querySelector(".trial-attempts").textContent = t.attempts;
    videoCell(row.querySelector(".trial-video"), t);
  }
}

// One player; a "play" button opens it in a row right below its trial, so the page stays
// where the reader is (nothing scrolls), and the caption says which trial it is.
document.addEventListener("click", (e) => {
  const b = e.target.closest("button.play");
  if (!b) return;
  const fig = document.getElementById("player");
  const video = document.getElementById("player-video");
  const row = b.closest("tr");
  let holder = document.getElementById("player-row");
  if (!holder) {
    holder = document.createElement("tr");
    holder.id = "player-row";
    const cell = document.createElement("td");
    cell.colSpan = row.children.length;
    holder.append(cell);
  }
  if (holder.previousElementSibling !== row) row.after(holder);
  holder.firstElementChild.append(fig);
  fig.hidden = false;
  video.src = b.dataset.src;
  document.getElementById("player-caption").textContent = b.dataset.caption;
  video.play().catch(() => {});
});

if (id && facts.dataset.active === "true" && "EventSource" in window) {
  const live = document.getElementById("live");
  const es = new EventSource(`/api/v1/submissions/${id}/events`);
  es.addEventListener("open", () => (live.hidden = false));
  es.addEventListener("status", (e) => {
    const s = JSON.parse(e.data);
    apply(s);
    if (!["queued", "running", "validating"].includes(s.state)) {
      es.close();
      live.hidden = true;
    }
  });
  // EventSource reconnects by itself after a dropped connection.
  es.addEventListener("error", () => (live.hidden = true));
}
