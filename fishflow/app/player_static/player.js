// fishflow player: plays the server's play list (rows + sprites) on a canvas at the source
// frame rate. Protocol and design: fishflow/player.py. World coordinates: x right, y down, pixels.
"use strict";
(() => {
  const canvas = document.getElementById("tank");
  const ctx = canvas.getContext("2d");
  const hud = Object.fromEntries(["mode", "fps", "goals", "status"].map((id) => [id, document.getElementById(id)]));
  const STEER_BODY_LENGTHS = 2, STEER_EVERY_MS = 150;
  const ARROWS = { ArrowLeft: [-1, 0], ArrowRight: [1, 0], ArrowUp: [0, -1], ArrowDown: [0, 1] };

  // Read by the tests; also handy from the console.
  const state = window.fishflowState = {
    connected: false, world: null, x: null, y: null, heading: null, node: null, mode: null, frame: -1,
    goal: null, goals: [], gv: 0, fps: 0, played: 0, drawn: 0, stalls: 0, spriteStalls: 0, buffered: 0, sprites: 0, errors: [], pulls: [], low: 0,
    steer: null, // the fish's position when an arrow key last set a goal, and that goal
  };
  const sprites = new Map(); // node -> decoded Image (null if it failed to decode)
  const buffer = [];         // rows received, not yet shown
  const drawTimes = [];      // performance.now() of each drawn frame in the last second
  const plate = new Image();
  let plateReady = false, ws = null, inflight = false, t0 = null, current = null, lastSteer = 0, lastHud = 0;
  plate.onload = () => { plateReady = true; };
  plate.src = "/plate.png";

  function send(msg) {
    if (ws && ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify(msg));
  }

  function setGoals(goals, gv) {
    if (gv < state.gv) return; // an older list, from frames buffered before the last click
    state.goals = goals; state.gv = gv; state.goal = goals.length ? goals[0] : null;
  }

  // Jitter buffer: refill once a third of lead_frames has played, or earlier when recent
  // answers were slow (a busy server), so that the slowest of the last pulls would still
  // arrive in time. More buffer means a new goal shows later, so it only grows when needed.
  function pull() {
    const w = state.world;
    state.buffered = buffer.length;
    if (!w || inflight) return;
    const step = Math.ceil(w.lead_frames / 3);
    const worst = Math.max(0, ...state.pulls.slice(-20).map((p) => p[1]));
    state.low = Math.min(w.max_frames - step, Math.max(w.lead_frames - step, Math.ceil((1.5 * worst * w.fps) / 1000)));
    if (buffer.length > state.low) return;
    inflight = performance.now();
    send({ type: "next", n: Math.min(w.max_frames, state.low + step - buffer.length) });
  }

  function addSprite(node, b64) {
    const img = new Image();
    img.src = "data:image/png;base64," + b64;
    img.decode().then(() => sprites.set(node, img), () => sprites.set(node, null))
      .finally(() => { state.sprites = sprites.size; });
  }

  function handle(msg) {
    if (msg.type === "world") {
      state.world = msg; state.connected = true;
      canvas.width = msg.width; canvas.height = msg.height;
      hud.status.textContent = "connected";
      pull();
    } else if (msg.type === "frames") {
      for (const [node, b64] of Object.entries(msg.sprites)) addSprite(node, b64);
      buffer.push(...msg.frames);
      const now = performance.now();
      state.pulls.push([now, now - inflight]); // [when answered, round trip ms]
      if (state.pulls.length > 200) state.pulls.shift();
      inflight = false;
      pull();
    } else if (msg.type === "goals") {
      setGoals(msg.goals, msg.gv);
    } else if (msg.type === "error") {
      if (msg.request === "next") inflight = false;
      state.errors.push(msg.message);
      hud.status.textContent = msg.message; hud.status.className = "error";
    }
  }

  function connect() {
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    ws = new WebSocket(`${proto}//${location.host}/ws`);
    ws.onmessage = (ev) => handle(JSON.parse(ev.data));
    ws.onclose = () => {
      state.connected = false;
      hud.status.textContent = "disconnected: reload the page"; hud.status.className = "error";
    };
  }

  // Frame clock: frame k of the play list is due at t0 + k / fps. When the next row (or its
  // sprite) is not there yet, the clock waits instead of jumping ahead later.
  function advance(now) {
    const w = state.world;
    if (t0 === null) t0 = now;
    const due = Math.floor(((now - t0) * w.fps) / 1000);
    let moved = false;
    while (state.played < due) {
      const row = buffer[0];
      if (!row || !plateReady || !sprites.has(row.node)) {
        t0 = now - (state.played * 1000) / w.fps;
        state.stalls += 1;
        if (row) state.spriteStalls += 1;
        break;
      }
      buffer.shift();
      current = row; state.played += 1; moved = true;
      if (row.goals) setGoals(row.goals, row.gv);
    }
    if (moved) {
      Object.assign(state, { x: current.x, y: current.y, heading: current.heading_deg, node: current.node,
        mode: current.mode, frame: current.frame });
    }
    return moved;
  }

  function draw() {
    const w = state.world;
    ctx.drawImage(plate, 0, 0);
    const [x0, y0, x1, y1] = w.legal;
    ctx.setLineDash([4, 4]); ctx.strokeStyle = "rgba(255,255,255,0.35)"; ctx.lineWidth = 1;
    ctx.strokeRect(x0, y0, x1 - x0, y1 - y0); ctx.setLineDash([]);
    let prev = [current.x, current.y];
    state.goals.forEach(([gx, gy], k) => {
      ctx.strokeStyle = k === 0 ? "rgba(255,230,90,0.9)" : "rgba(255,230,90,0.5)";
      ctx.beginPath(); ctx.moveTo(prev[0], prev[1]); ctx.lineTo(gx, gy); ctx.stroke();
      ctx.beginPath(); ctx.arc(gx, gy, w.body_length, 0, 2 * Math.PI); ctx.stroke();
      ctx.fillStyle = ctx.strokeStyle; ctx.font = "12px sans-serif"; ctx.fillText(String(k + 1), gx + 4, gy - 4);
      prev = [gx, gy];
    });
    const img = sprites.get(current.node);
    if (img) {
      const cx = Math.floor(current.x + 0.5), cy = Math.floor(current.y + 0.5);
      const turn = current.rotation_deg || 0;
      if (Math.abs(turn) < 1e-3) {
        ctx.drawImage(img, cx - (img.width >> 1), cy - (img.height >> 1));
      } else {  // counter-clockwise on screen is a negative canvas angle (y points down)
        ctx.save(); ctx.translate(cx, cy); ctx.rotate(-turn * Math.PI / 180);
        ctx.drawImage(img, -(img.width >> 1), -(img.height >> 1)); ctx.restore();
      }
    }
  }

  function updateHud(now) {
    if (now - lastHud < 250) return;
    lastHud = now;
    hud.mode.textContent = state.mode === "nn" ? "neural network" : state.mode === "video" ? "video loop" : "-";
    hud.mode.className = state.mode || "";
    hud.fps.textContent = state.fps.toFixed(0);
    hud.goals.textContent = state.goals.length ? state.goals.map(([x, y]) => `(${x.toFixed(0)}, ${y.toFixed(0)})`).join(" ") : "none";
  }

  function tick(now) {
    if (state.world) {
      if (advance(now)) {
        draw();
        state.drawn += 1;
        drawTimes.push(now);
      }
      while (drawTimes.length && drawTimes[0] <= now - 1000) drawTimes.shift();
      state.fps = drawTimes.length;
      pull();
      updateHud(now);
    }
    requestAnimationFrame(tick);
  }

  function clampToLegal(x, y) {
    const [x0, y0, x1, y1] = state.world.legal;
    return [Math.min(x1, Math.max(x0, x)), Math.min(y1, Math.max(y0, y))];
  }

  canvas.addEventListener("click", (e) => {
    if (!state.world) return;
    const r = canvas.getBoundingClientRect();
    const [x, y] = clampToLegal(((e.clientX - r.left) * canvas.width) / r.width, ((e.clientY - r.top) * canvas.height) / r.height);
    send({ type: "goal", x, y, queue: e.shiftKey });
    canvas.focus();
  });

  document.addEventListener("keydown", (e) => {
    if (!state.world || state.x === null) return;
    if (e.key === "Escape") { send({ type: "clear" }); return; }
    const dir = ARROWS[e.key];
    if (!dir) return;
    e.preventDefault();
    const now = performance.now();
    if (now - lastSteer < STEER_EVERY_MS) return; // key repeat would otherwise flood the server
    lastSteer = now;
    const reach = STEER_BODY_LENGTHS * state.world.body_length;
    const [x, y] = clampToLegal(state.x + dir[0] * reach, state.y + dir[1] * reach);
    state.steer = { from: [state.x, state.y], goal: [x, y] };
    send({ type: "goal", x, y, queue: false });
  });

  connect();
  requestAnimationFrame(tick);
})();
