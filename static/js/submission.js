// Live status of a submission page: polls its JSON while it is queued or running.
const facts = document.getElementById("submission");
const id = facts?.dataset.id;

function fmt(v, unit) {
  return v === null || v === undefined ? "—" : `${Number(v).toFixed(1)} ${unit}`;
}

async function refresh() {
  const res = await fetch(`/api/v1/submissions/${id}`, { headers: { Accept: "application/json" } });
  if (!res.ok) return false;
  const s = await res.json();
  const state = document.getElementById("submission-state");
  state.textContent = s.state;
  state.className = `status state-${s.state}`;
  document.getElementById("submission-queue").textContent =
    s.queue_position === null ? "—" : `${s.queue_position} trials ahead; next start about ${new Date(s.estimated_start).toLocaleTimeString()}`;
  for (const t of s.trials) {
    const row = document.querySelector(`tr[data-trial="${t.id}"]`);
    if (!row) continue;
    const cell = row.querySelector(".trial-state span");
    cell.textContent = t.state;
    cell.className = `status state-${t.state}`;
    row.querySelector(".trial-reward").textContent = fmt(t.reward_g, "g");
    row.querySelector(".trial-success").textContent = t.success === null ? "—" : t.success ? "yes" : "no";
    row.querySelector(".trial-inference").textContent = fmt(t.inference_ms, "ms");
    row.querySelector(".trial-attempts").textContent = t.attempts;
  }
  return s.state === "queued" || s.state === "running";
}

async function loop() {
  let again = true;
  try {
    again = await refresh();
  } catch {
    // Offline for a moment: keep trying.
  }
  if (again) setTimeout(loop, 2000);
}

if (id && facts.dataset.active === "true") setTimeout(loop, 1000);
