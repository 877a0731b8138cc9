// The operator console (`/robots/{id}/teleop`): one WebSocket, `portal.teleop.v1`
// (docs/teleop.md). Commands go out at 30 Hz; the worker applies the safety limits, so this
// page only says what the operator wants. The arm moves only while a motion key, a touch
// button or the gamepad's LB is held (the deadman).

import { csrfToken } from '/static/js/portal.js';

const HZ = 30;
// An operator may delete their newest take this long after saving it (episodes::TAKE_DISCARD_WINDOW_MS).
const TAKE_DELETE_WINDOW_MS = 10 * 60_000;
const LINEAR = 0.15; // m/s per held key
const ANGULAR = 0.6; // rad/s
const DEAD_ZONE = 0.15;
// QA flags a take idle for longer than this at its start or its end (docs/teleop.md, Takes);
// a joint that moved less than STILL_RAD did not move.
const MAX_IDLE_S = 3;
const STILL_RAD = 1e-3;

const KEYS = {
  KeyW: ['x', 1], ArrowUp: ['x', 1], KeyS: ['x', -1], ArrowDown: ['x', -1],
  KeyA: ['y', 1], ArrowLeft: ['y', 1], KeyD: ['y', -1], ArrowRight: ['y', -1],
  KeyR: ['z', 1], KeyF: ['z', -1], KeyQ: ['yaw', 1], KeyE: ['yaw', -1],
};
const TOUCH = { 'x+': ['x', 1], 'x-': ['x', -1], 'y+': ['y', 1], 'y-': ['y', -1], 'z+': ['z', 1], 'z-': ['z', -1], 'yaw+': ['yaw', 1], 'yaw-': ['yaw', -1] };

function start(root) {
  const $ = (id) => document.getElementById(id);
  const canvas = $('camera');
  const ctx2d = canvas.getContext('2d');
  // Motion keys held down (each is the deadman too).
  const held = new Set();
  const touchHeld = new Set();
  let gripper = 0;
  let seq = 0;
  let control = false;
  let lastRtt = null;
  let lastAck = null;
  let frames = 0, lastSeq = null, dropped = 0, fpsAt = performance.now();
  let gamepadA = false;
  // Shift held: the deadman without motion (taking over from a policy and holding the arm).
  let shiftHeld = false;
  let mySession = null;
  let ended = false;
  let idle = null;
  // Which way the streamed camera looks (from the cell's state), and the frame of reference
  // the keys move in: "screen" turns them by the camera's view, "base" is the robot's own.
  let view = null;
  const frameSelect = $('frame');
  const setFrame = (value) => {
    const wanted = value === 'base' || !view ? 'base' : 'screen';
    frameSelect.value = wanted;
    root.dataset.frame = wanted;
    for (const el of root.querySelectorAll('[data-screen]')) el.textContent = el.dataset[wanted];
    $('frame-hint').textContent = view
      ? (wanted === 'screen' ? 'The keys move the tool the way the picture shows it.' : 'The keys move the tool in the robot base\'s frame: forward is away from the base, left as the base faces.')
      : 'This cell does not say where its camera looks: the keys move the tool in the robot base\'s frame.';
  };
  frameSelect.addEventListener('change', () => {
    try { localStorage.setItem('portal.teleop.frame', frameSelect.value); } catch (_) { /* private mode */ }
    setFrame(frameSelect.value);
  });
  const preferredFrame = () => { try { return localStorage.getItem('portal.teleop.frame') || 'screen'; } catch (_) { return 'screen'; } };
  frameSelect.querySelector('option[value=screen]').disabled = true;
  setFrame('base');

  const url = new URL(`/api/v1/robots/${root.dataset.robotId}/teleop`, location.href);
  url.protocol = location.protocol === 'https:' ? 'wss:' : 'ws:';
  if (root.dataset.takeOver === 'true') url.searchParams.set('take_over', '1');
  if (new URLSearchParams(location.search).get('watch') === '1') url.searchParams.set('watch', '1');
  const ws = new WebSocket(url, 'portal.teleop.v1');
  ws.binaryType = 'arraybuffer';

  const send = (m) => { if (ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify(m)); };
  const notice = (level, text) => {
    const li = document.createElement('li');
    li.className = level;
    li.textContent = `${new Date().toISOString().slice(11, 19)} UTC · ${text}`;
    const list = $('notices');
    list.prepend(li);
    while (list.children.length > 20) list.lastChild.remove();
  };

  const banner = (level, text, offer) => {
    const b = $('console-banner');
    b.className = `console-banner flash flash-${level}`;
    $('banner-text').textContent = text;
    $('banner-drive').hidden = !offer;
    $('banner-watch').hidden = !offer;
    b.hidden = false;
    root.dataset.banner = text;
  };
  const unbanner = () => { $('console-banner').hidden = true; root.dataset.banner = ''; };

  // Control ended (taken over, e-stopped, the mode switched, the link lost): said at the top at
  // once, with who did it; the controls freeze and the console offers to drive again or watch.
  function lost(detail, nowDriving) {
    if (ended) return;
    ended = true;
    const wasDriving = control;
    control = false;
    held.clear();
    touchHeld.clear();
    const take = root.dataset.recording;
    const parts = [wasDriving ? `You no longer drive ${root.dataset.robotName || 'this robot'}: ${detail}.` : `The console closed: ${detail}.`];
    if (nowDriving) parts.push(`${nowDriving} drives now.`);
    if (wasDriving) parts.push(take ? `The arm holds; take ${take} was kept as interrupted.` : 'The arm holds.');
    banner('error', parts.join(' '), true);
    for (const el of root.querySelectorAll('button, input, select, textarea')) el.disabled = true;
    $('role').textContent = nowDriving ? `not driving · driven by ${nowDriving}` : 'not driving';
    $('holding').textContent = '—';
    if (take) $('take-status').textContent = `Take ${take} interrupted (kept).`;
    $('take-idle').hidden = true;
    root.dataset.recording = '';
    root.dataset.control = 'false';
    root.dataset.state = 'ended';
  }

  let opened = false;
  ws.addEventListener('open', () => { opened = true; $('conn').textContent = 'connected'; });
  // Leaving the page releases the lock at once (and a page restored from the back-forward
  // cache starts a fresh console).
  window.addEventListener('pagehide', () => ws.close(1000, 'the page was closed'));
  window.addEventListener('pageshow', (e) => { if (e.persisted) location.reload(); });
  ws.addEventListener('close', (e) => {
    $('conn').textContent = `closed${e.reason ? ': ' + e.reason : ''}`;
    // A socket refused before it opened (429 when the robot has as many consoles as it
    // serves) leaves the browser no status to read: say what it may have been.
    const why = !opened
      ? 'the portal did not open the console: it may be unreachable, or the robot may have as many consoles open as it serves (or you as many as one user may); close one and reload'
      : e.reason && e.reason !== 'session ended' ? e.reason : 'the link to the portal closed';
    lost(why, null);
    root.dataset.state = 'closed';
  });
  ws.addEventListener('message', (e) => {
    if (typeof e.data !== 'string') return frame(e.data);
    const m = JSON.parse(e.data);
    if (m.type === 'welcome') {
      control = m.control;
      mySession = m.session_id;
      root.dataset.robotName = m.robot;
      $('role').textContent = m.control ? 'you are driving' : `watching${m.operator ? ' · driven by ' + m.operator : ''}`;
      root.dataset.control = String(m.control);
      if (!m.control && !m.operator) banner('info', 'No one is driving this robot. You are watching.', true);
      const select = $('take-policy');
      for (const p of m.policies || []) {
        const o = document.createElement('option');
        o.value = JSON.stringify(p.choice);
        o.textContent = p.label;
        select.append(o);
      }
    } else if (m.type === 'control') {
      controlChanged(m);
    } else if (m.type === 'state') {
      state(m);
    } else if (m.type === 'episode') {
      episode(m);
    } else if (m.type === 'notice') {
      notice(m.level, m.text);
    }
  });

  // Who drives changed. A driving console that is no longer the driving session lost control;
  // a watcher follows who drives.
  function controlChanged(m) {
    if (control) {
      if (m.session_id !== mySession) lost(m.detail || 'control ended', m.operator);
      return;
    }
    if (ended) return;
    if (m.session_id) {
      $('role').textContent = `watching · driven by ${m.operator}`;
      unbanner();
    } else {
      $('role').textContent = 'watching · no one is driving';
      banner('info', `No one is driving this robot now (${m.detail}). You are watching.`, true);
    }
  }

  // A countdown to QA's idle limit while a take records: idle at the start until the arm first
  // moves, idle at the end once it stops.
  function idleCountdown(s) {
    const el = $('take-idle');
    if (!s.recording || !control) {
      idle = null;
      el.hidden = true;
      root.dataset.idle = '';
      return;
    }
    const t = s.recording.elapsed_s;
    if (!idle || idle.take !== s.recording.take) idle = { take: s.recording.take, ref: s.joints, movedAt: null };
    if (s.joints.some((q, i) => Math.abs(q - idle.ref[i]) > STILL_RAD)) {
      idle.ref = s.joints;
      idle.movedAt = t;
    }
    const since = idle.movedAt === null ? t : t - idle.movedAt;
    if (since < 1) {
      el.hidden = true;
      root.dataset.idle = '';
      return;
    }
    const left = MAX_IDLE_S - since;
    if (idle.movedAt === null) {
      el.textContent = left > 0
        ? `Move within ${left.toFixed(1)} s: QA fails a take idle for more than ${MAX_IDLE_S} s at its start.`
        : `Idle for more than ${MAX_IDLE_S} s at the start: this take will fail QA. Redo it.`;
      root.dataset.idle = 'start';
    } else {
      el.textContent = left > 0
        ? `Idle ${since.toFixed(1)} s: move, or stop and save within ${left.toFixed(1)} s (QA fails more than ${MAX_IDLE_S} s idle at the end).`
        : `Idle for more than ${MAX_IDLE_S} s: saved now, this take fails QA (idle at the end). Move again first.`;
      root.dataset.idle = 'end';
    }
    el.hidden = false;
  }

  function state(s) {
    if (ended) return;
    if (s.view && !view) {
      view = s.view;
      frameSelect.querySelector('option[value=screen]').disabled = false;
      setFrame(preferredFrame());
    }
    if (s.echo_sent_ms != null && s.ack_seq !== lastAck) {
      lastAck = s.ack_seq;
      const rtt = performance.now() - s.echo_sent_ms;
      if (rtt >= 0 && rtt < 60000) {
        lastRtt = rtt;
        $('rtt').textContent = `${rtt.toFixed(1)} ms`;
      }
    }
    $('holding').textContent = s.holding ? `holding (${s.holding})${s.detail ? ' · ' + s.detail : ''}` : `moving${s.clamped.length ? ' · limited: ' + s.clamped.join(', ') : ''}`;
    assisted(s.assist);
    root.dataset.holding = s.holding || '';
    $('gripper').textContent = s.gripper >= 0.5 ? 'closed' : 'open';
    const p = s.ee_position.map((v) => v.toFixed(3));
    $('ee').textContent = `x ${p[0]} y ${p[1]} z ${p[2]} m`;
    root.dataset.ee = s.ee_position.join(',');
    $('joints').textContent = s.joints.map((q) => q.toFixed(3)).join(' ');
    if (s.recording) $('take-status').textContent = `Recording take ${s.recording.take} · ${s.recording.elapsed_s.toFixed(1)} s`;
    else if (root.dataset.recording) $('take-status').textContent = 'No take running.';
    root.dataset.recording = s.recording ? String(s.recording.take) : '';
    idleCountdown(s);
  }

  // An assisted take: who drives, why the policy waits, and what it commands (its flange
  // velocity and gripper before the safety filter). While the policy drives, the console's
  // gripper follows the policy's, so taking over does not drop what it holds.
  function assisted(a) {
    const el = $('assist');
    if (!a) {
      el.textContent = '— (the operator drives)';
      root.dataset.assist = '';
      return;
    }
    const v = a.linear.map((x) => x.toFixed(2)).join(', ');
    const grip = a.gripper >= 0.5 ? 'closed' : 'open';
    const mine = `${a.intervention_steps} of ${a.steps} steps yours`;
    if (a.intervention) {
      el.textContent = `${a.policy}: you drive (taken over; release to hand back) · ${mine}`;
      root.dataset.assist = 'operator';
    } else if (a.paused) {
      el.textContent = `${a.policy} waits: ${a.paused} · ${mine}`;
      root.dataset.assist = 'paused';
    } else {
      el.textContent = `${a.policy} drives: [${v}] m/s, gripper ${grip} · hold Shift to take over · ${mine}`;
      root.dataset.assist = 'policy';
      setGripper(a.gripper >= 0.5 ? 1 : 0);
    }
    root.dataset.interventions = String(a.intervention_steps);
  }

  function episode(m) {
    const said = { saved: 'saved', discarded: 'discarded', interrupted: 'interrupted (kept)', failed: 'failed' };
    if (ended) return;
    if (!m.outcome) {
      $('take-status').textContent = `Recording take ${m.take}…`;
      $('take-qa').textContent = '';
      offerDelete(null);
      root.dataset.recording = String(m.take);
      return;
    }
    $('take-status').textContent = `Take ${m.take} ${said[m.outcome] || m.outcome}${m.detail ? ': ' + m.detail : ''}.`;
    const qa = $('take-qa');
    qa.textContent = m.qa_status ? `QA ${m.qa_status}${m.qa_detail ? ': ' + m.qa_detail : ''}` : '';
    qa.dataset.qa = m.qa_status || '';
    if (m.episode_id) qa.dataset.episode = m.episode_id;
    offerDelete(m.episode_id && control ? { id: m.episode_id, take: m.take } : null);
  }

  // "Delete this take": the newest take, for a while after it was saved (the portal decides).
  let deleteTimer = null;
  function offerDelete(take) {
    clearTimeout(deleteTimer);
    const row = $('take-delete-row');
    row.hidden = !take;
    row.dataset.episode = take ? take.id : '';
    row.dataset.take = take ? String(take.take) : '';
    if (take) deleteTimer = setTimeout(() => offerDelete(null), TAKE_DELETE_WINDOW_MS);
  }
  $('take-delete').addEventListener('click', async () => {
    const row = $('take-delete-row');
    const id = row.dataset.episode;
    if (!id) return;
    $('take-delete').disabled = true;
    try {
      const res = await fetch(`/api/v1/teleop/episodes/${encodeURIComponent(id)}/discard`, {
        method: 'POST', credentials: 'same-origin', headers: { 'X-CSRF-Token': csrfToken(), Accept: 'application/json' },
      });
      if (res.ok) {
        $('take-status').textContent = `Take ${row.dataset.take} deleted: it left your demonstrations (an admin can still see it).`;
        $('take-qa').dataset.deleted = id;
        offerDelete(null);
      } else {
        const body = await res.json().catch(() => ({}));
        $('take-status').textContent = `The take was not deleted: ${body.error || `HTTP ${res.status}`}.`;
      }
    } catch (e) {
      $('take-status').textContent = `The take was not deleted: ${e.message}.`;
    } finally {
      $('take-delete').disabled = false;
    }
  });

  async function frame(buf) {
    if (ended) return;
    const v = new DataView(buf);
    if (buf.byteLength < 26 || v.getUint32(0) !== 0x50544631) return;
    const sequence = v.getUint32(8);
    if (lastSeq !== null && sequence > lastSeq + 1) dropped += sequence - lastSeq - 1;
    lastSeq = sequence;
    frames += 1;
    root.dataset.frames = String(Number(root.dataset.frames || 0) + 1);
    try {
      const bmp = await createImageBitmap(new Blob([new Uint8Array(buf, 24)], { type: 'image/jpeg' }));
      ctx2d.drawImage(bmp, 0, 0, canvas.width, canvas.height);
      bmp.close();
    } catch (_) { /* a frame that does not decode is skipped */ }
    const now = performance.now();
    if (now - fpsAt >= 1000) {
      $('fps').textContent = `${(frames * 1000 / (now - fpsAt)).toFixed(0)} fps · ${v.getUint16(20)}×${v.getUint16(22)}`;
      $('dropped').textContent = String(dropped);
      frames = 0;
      fpsAt = now;
    }
  }

  // The Stop button stops the arm for whoever presses it: a watcher's stop holds the driver's
  // arm too, and the portal tells every console who stopped it.
  function stop() {
    held.clear();
    touchHeld.clear();
    shiftHeld = false;
    if (ws.readyState !== WebSocket.OPEN) {
      notice('error', 'not connected: this Stop reached no robot');
      return;
    }
    send({ type: 'stop' });
    if (control) notice('info', 'stopped: release every key and button to re-arm');
  }

  const gripperButton = document.querySelector('#touch-pad [data-gripper]');
  const setGripper = (value) => {
    gripper = value;
    gripperButton.setAttribute('aria-pressed', String(gripper === 1));
    gripperButton.textContent = gripper ? 'Open gripper' : 'Close gripper';
    root.dataset.gripperWanted = String(gripper);
  };
  const toggleGripper = () => setGripper(gripper ? 0 : 1);

  const typing = (e) => ['INPUT', 'TEXTAREA', 'SELECT'].includes(e.target.tagName);
  document.addEventListener('keydown', (e) => {
    if (typing(e)) return;
    if (e.code === 'Space' || e.code === 'Escape') { e.preventDefault(); stop(); return; }
    if (e.code === 'KeyG' && !e.repeat) { toggleGripper(); return; }
    // Record-time keys, as LeRobot's recorder has them: Enter starts a take or ends it and
    // saves it with the outcome chosen, Backspace re-records with the same labels, Delete
    // discards. (A focused button or link keeps Enter for itself.)
    const take = { Enter: root.dataset.recording ? 'take-save' : 'take-start', NumpadEnter: root.dataset.recording ? 'take-save' : 'take-start', Backspace: 'take-redo', Delete: 'take-discard' }[e.code];
    if (take && !(e.code.endsWith('Enter') && ['BUTTON', 'A'].includes(e.target.tagName))) {
      e.preventDefault();
      if (!e.repeat) $(take).click();
      return;
    }
    if (e.key === 'Shift') { shiftHeld = true; return; }
    if (KEYS[e.code]) { e.preventDefault(); held.add(e.code); }
  });
  document.addEventListener('keyup', (e) => { held.delete(e.code); if (e.key === 'Shift') shiftHeld = false; });
  window.addEventListener('blur', () => { held.clear(); shiftHeld = false; });
  $('stop').addEventListener('click', stop);

  // On a phone the console is the page: camera, Stop and pad in one screen, not under the menu.
  const touchPad = $('touch-pad');
  if (getComputedStyle(touchPad).display !== 'none' && touchPad.getBoundingClientRect().bottom > window.innerHeight) {
    window.scrollTo(0, window.scrollY + document.querySelector('.console-view').getBoundingClientRect().top - 8);
  }

  for (const b of document.querySelectorAll('#touch-pad [data-move]')) {
    const on = (e) => { e.preventDefault(); touchHeld.add(b.dataset.move); };
    const off = () => touchHeld.delete(b.dataset.move);
    b.addEventListener('pointerdown', on);
    for (const ev of ['pointerup', 'pointerleave', 'pointercancel']) b.addEventListener(ev, off);
  }
  gripperButton.addEventListener('click', toggleGripper);
  // Enter in a field of the take form must never reload the page (and end the take).
  $('take-form').addEventListener('submit', (e) => e.preventDefault());

  const labels = () => ({ task: $('take-task').value, target: $('take-target').value, material: $('take-material').value, location: $('take-location').value });
  // What drives the take: a submission number typed in, else the list's choice (the portal
  // decides whether the operator may run it).
  const policy = () => {
    const id = Number($('take-policy-id').value);
    if (Number.isInteger(id) && id > 0) return { kind: 'submission', id };
    return $('take-policy').value ? JSON.parse($('take-policy').value) : null;
  };
  const startTake = () => send({ type: 'start_episode', labels: labels(), policy: policy() });
  $('take-start').addEventListener('click', startTake);
  $('take-redo').addEventListener('click', () => { send({ type: 'discard_episode' }); startTake(); });
  const noTake = (what) => {
    if (root.dataset.recording) return false;
    $('take-status').textContent = `No take is running: nothing to ${what}. Press Start take first.`;
    notice('warning', `nothing to ${what}: no take is running`);
    return true;
  };
  $('take-discard').addEventListener('click', () => { if (!noTake('discard')) send({ type: 'discard_episode' }); });
  $('take-save').addEventListener('click', () => {
    if (noTake('save')) return;
    const s = $('take-success').value;
    const r = $('take-reward').value;
    send({ type: 'stop_episode', verdict: { success: s === '' ? null : s === 'yes', reward_g: r === '' ? null : Number(r), notes: $('take-notes').value } });
  });

  // The command loop: what is held now, 30 times a second.
  setInterval(() => {
    if (!control || ws.readyState !== WebSocket.OPEN) return;
    const axis = { x: 0, y: 0, z: 0, yaw: 0 };
    for (const code of held) { const [a, s] = KEYS[code]; axis[a] += s; }
    for (const t of touchHeld) { const [a, s] = TOUCH[t]; axis[a] += s; }
    let deadman = held.size > 0 || touchHeld.size > 0 || shiftHeld;
    const pad = [...(navigator.getGamepads ? navigator.getGamepads() : [])].find((g) => g && g.connected);
    if (pad) {
      const dz = (v) => (Math.abs(v) < DEAD_ZONE ? 0 : (v - Math.sign(v) * DEAD_ZONE) / (1 - DEAD_ZONE));
      const lb = pad.buttons[4] && pad.buttons[4].pressed;
      if (lb) {
        deadman = true;
        axis.x += -dz(pad.axes[1] || 0);
        axis.y += -dz(pad.axes[0] || 0);
        axis.z += -dz(pad.axes[3] || 0);
        axis.yaw += -dz(pad.axes[2] || 0);
      }
      const a = pad.buttons[0] && pad.buttons[0].pressed;
      if (a && !gamepadA) toggleGripper();
      gamepadA = a;
    }
    const clamp = (v) => Math.max(-1, Math.min(1, v));
    // Forward/back and left/right in the chosen frame, turned into the base's x and y: on the
    // screen, forward is into the picture and left is against the screen's right.
    let [vx, vy] = [clamp(axis.x), clamp(axis.y)];
    if (view && root.dataset.frame === 'screen') {
      [vx, vy] = [view.away[0] * vx - view.right[0] * vy, view.away[1] * vx - view.right[1] * vy];
    }
    seq += 1;
    send({
      type: 'command',
      seq,
      sent_ms: performance.now(),
      linear: [vx * LINEAR, vy * LINEAR, clamp(axis.z) * LINEAR],
      angular: [0, 0, clamp(axis.yaw) * ANGULAR],
      gripper,
      deadman,
      rtt_ms: lastRtt,
    });
  }, 1000 / HZ);
}

// Last, after the constants above exist.
const root = document.getElementById('console');
if (root) start(root);
