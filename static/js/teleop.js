// The operator console (`/robots/{id}/teleop`): one WebSocket, `portal.teleop.v1`
// (docs/teleop.md). Commands go out at 30 Hz; the worker applies the safety limits, so this
// page only says what the operator wants. The arm moves only while a motion key, a touch
// button or the gamepad's LB is held (the deadman).

const HZ = 30;
const LINEAR = 0.15; // m/s per held key
const ANGULAR = 0.6; // rad/s
const DEAD_ZONE = 0.15;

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
  const held = new Set();
  const touchHeld = new Set();
  let gripper = 0;
  let seq = 0;
  let control = false;
  let lastRtt = null;
  let lastAck = null;
  let frames = 0, lastSeq = null, dropped = 0, fpsAt = performance.now();
  let gamepadA = false;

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

  ws.addEventListener('open', () => { $('conn').textContent = 'connected'; });
  // Leaving the page releases the lock at once (and a page restored from the back-forward
  // cache starts a fresh console).
  window.addEventListener('pagehide', () => ws.close(1000, 'the page was closed'));
  window.addEventListener('pageshow', (e) => { if (e.persisted) location.reload(); });
  ws.addEventListener('close', (e) => {
    $('conn').textContent = `closed${e.reason ? ': ' + e.reason : ''}`;
    control = false;
    $('role').textContent = 'disconnected';
    root.dataset.state = 'closed';
  });
  ws.addEventListener('message', (e) => {
    if (typeof e.data !== 'string') return frame(e.data);
    const m = JSON.parse(e.data);
    if (m.type === 'welcome') {
      control = m.control;
      $('role').textContent = m.control ? 'you are driving' : `watching${m.operator ? ' · driven by ' + m.operator : ''}`;
      root.dataset.control = String(m.control);
    } else if (m.type === 'state') {
      state(m);
    } else if (m.type === 'episode') {
      episode(m);
    } else if (m.type === 'notice') {
      notice(m.level, m.text);
    }
  });

  function state(s) {
    if (s.echo_sent_ms != null && s.ack_seq !== lastAck) {
      lastAck = s.ack_seq;
      const rtt = performance.now() - s.echo_sent_ms;
      if (rtt >= 0 && rtt < 60000) {
        lastRtt = rtt;
        $('rtt').textContent = `${rtt.toFixed(1)} ms`;
      }
    }
    $('holding').textContent = s.holding ? `holding (${s.holding})${s.detail ? ' · ' + s.detail : ''}` : `moving${s.clamped.length ? ' · limited: ' + s.clamped.join(', ') : ''}`;
    root.dataset.holding = s.holding || '';
    $('gripper').textContent = s.gripper >= 0.5 ? 'closed' : 'open';
    const p = s.ee_position.map((v) => v.toFixed(3));
    $('ee').textContent = `x ${p[0]} y ${p[1]} z ${p[2]} m`;
    root.dataset.ee = s.ee_position.join(',');
    $('joints').textContent = s.joints.map((q) => q.toFixed(3)).join(' ');
    $('take-status').textContent = s.recording ? `Recording take ${s.recording.take} · ${s.recording.elapsed_s.toFixed(1)} s` : 'No take running.';
    root.dataset.recording = s.recording ? String(s.recording.take) : '';
  }

  function episode(m) {
    const said = { saved: 'saved', discarded: 'discarded', interrupted: 'interrupted (kept)', failed: 'failed' };
    if (!m.outcome) {
      $('take-status').textContent = `Recording take ${m.take}…`;
      $('take-qa').textContent = '';
      return;
    }
    $('take-status').textContent = `Take ${m.take} ${said[m.outcome] || m.outcome}${m.detail ? ': ' + m.detail : ''}.`;
    const qa = $('take-qa');
    qa.textContent = m.qa_status ? `QA ${m.qa_status}${m.qa_detail ? ': ' + m.qa_detail : ''}` : '';
    qa.dataset.qa = m.qa_status || '';
    if (m.episode_id) qa.dataset.episode = m.episode_id;
  }

  async function frame(buf) {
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
      $('fps').textContent = `${(frames * 1000 / (now - fpsAt)).toFixed(0)} fps`;
      $('dropped').textContent = String(dropped);
      frames = 0;
      fpsAt = now;
    }
  }

  function stop() {
    held.clear();
    touchHeld.clear();
    send({ type: 'stop' });
    notice('info', 'stopped: release every key and button to re-arm');
  }

  const typing = (e) => ['INPUT', 'TEXTAREA', 'SELECT'].includes(e.target.tagName);
  document.addEventListener('keydown', (e) => {
    if (typing(e)) return;
    if (e.code === 'Space' || e.code === 'Escape') { e.preventDefault(); stop(); return; }
    if (e.code === 'KeyG' && !e.repeat) { gripper = gripper ? 0 : 1; return; }
    if (KEYS[e.code]) { e.preventDefault(); held.add(e.code); }
  });
  document.addEventListener('keyup', (e) => { held.delete(e.code); });
  window.addEventListener('blur', () => held.clear());
  $('stop').addEventListener('click', stop);

  for (const b of document.querySelectorAll('#touch-pad [data-move]')) {
    const on = (e) => { e.preventDefault(); touchHeld.add(b.dataset.move); };
    const off = () => touchHeld.delete(b.dataset.move);
    b.addEventListener('pointerdown', on);
    for (const ev of ['pointerup', 'pointerleave', 'pointercancel']) b.addEventListener(ev, off);
  }
  document.querySelector('#touch-pad [data-gripper]').addEventListener('click', () => { gripper = gripper ? 0 : 1; });

  const labels = () => ({ task: $('take-task').value, target: $('take-target').value, material: $('take-material').value, location: $('take-location').value });
  $('take-start').addEventListener('click', () => send({ type: 'start_episode', labels: labels() }));
  $('take-redo').addEventListener('click', () => { send({ type: 'discard_episode' }); send({ type: 'start_episode', labels: labels() }); });
  $('take-discard').addEventListener('click', () => send({ type: 'discard_episode' }));
  $('take-save').addEventListener('click', () => {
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
    let deadman = held.size > 0 || touchHeld.size > 0;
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
      if (a && !gamepadA) gripper = gripper ? 0 : 1;
      gamepadA = a;
    }
    const clamp = (v) => Math.max(-1, Math.min(1, v));
    seq += 1;
    send({
      type: 'command',
      seq,
      sent_ms: performance.now(),
      linear: [clamp(axis.x) * LINEAR, clamp(axis.y) * LINEAR, clamp(axis.z) * LINEAR],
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
