// fishflow player: plays the server's play list (rows; sprites from the atlas, fetched once) on a
// canvas at the source frame rate: one fish, or a tank of N (world.fish > 0; fish 0 drawn first, at the
// bottom). Protocol and design: fishflow/app/player.py. World coordinates: x right, y down, pixels;
// angles degrees counter-clockwise on screen.
"use strict";
(() => {
  const canvas = document.getElementById("tank");
  const ctx = canvas.getContext("2d");
  const hud = Object.fromEntries(["mode", "fps", "goals", "status", "note"].map((id) => [id, document.getElementById(id)]));
  const STEER_BODY_LENGTHS = 2, STEER_EVERY_MS = 150, NOTE_MS = 4000;
  const ARROWS = { ArrowLeft: [-1, 0], ArrowRight: [1, 0], ArrowUp: [0, -1], ArrowDown: [0, 1] };

  // Read by the tests; also handy from the console.
  const state = window.fishflowState = {
    connected: false, world: null, x: null, y: null, heading: null, node: null, mode: null, frame: -1,
    goal: null, goals: [], gv: 0, fps: 0, played: 0, drawn: 0, stalls: 0, spriteStalls: 0, buffered: 0, sprites: 0,
    errors: [], pulls: [], low: 0, reconnects: 0, note: "",
    steer: null, // the fish's position when an arrow key last set a goal, that goal and the turn off the arrow
    wsBytes: 0, replies: [], atlasBytes: 0, atlasReady: null, // [bytes, frames, when] of each frames message
    reachedAt: null, // the fish's position on the frame that last reached a goal, and frames played then
    answered: null, // [gv, goals, frames played] of the server's last answer to a goal or a feed
    tank: false, fish: [], reached: 0, feeds: 0, // a tank: each fish's {x, y, node, mode, heading}; goals reached; feeds sent
  };
  const sprites = new Map(); // node -> decoded Image, for nodes sent with the frames (null if it failed)
  const frames = new Map();  // node -> [page index, atlas frame]
  let pages = [], pageReady = [], atlasUrl = null;
  const buffer = [];         // rows received, not yet shown
  const drawTimes = [];      // performance.now() of each drawn frame in the last second
  const plate = new Image();
  let plateReady = false, ws = null, inflight = false, t0 = null, current = null, lastSteer = 0, lastHud = 0;
  let attempt = 0, noteUntil = 0, pointer = null; // pointer: the last mouse position on the canvas (world px)
  plate.onload = () => { plateReady = true; };
  plate.src = "/plate.png";

  function send(msg) {
    if (ws && ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify(msg));
  }

  function note(text, kind) { // a message that stays a few seconds, then the status shows again
    state.note = text; hud.note.textContent = text; hud.note.className = kind || "note";
    noteUntil = performance.now() + NOTE_MS;
  }

  function setGoals(goals, gv, reached) {
    if (gv < state.gv) return; // an older list, from frames buffered before the last click
    if (reached) { // the frame that reached it is the one playing now
      state.reached += Math.max(0, state.goals.length - goals.length);
      if (!current.fish) state.reachedAt = [current.x, current.y, state.played];
    }
    state.goals = goals; state.gv = gv; state.goal = goals.length ? goals[0] : null;
  }

  // Jitter buffer: refill once a third of lead_frames has played, or earlier when recent
  // answers were slow (a busy server), so that the slowest of the last pulls would still
  // arrive in time. More buffer means a new goal shows later, so it only grows when needed.
  function pull() {
    const w = state.world;
    state.buffered = buffer.length;
    if (!w || inflight || !state.connected) return;
    const step = Math.ceil(w.lead_frames / 3);
    const worst = Math.max(0, ...state.pulls.slice(-20).map((p) => p[1]));
    state.low = Math.min(w.max_frames - step, Math.max(w.lead_frames - step, Math.ceil((1.5 * worst * w.fps) / 1000)));
    if (buffer.length > state.low) return;
    inflight = performance.now();
    // the frames held go with it: the server serves the page before clients that pull without playing
    send({ type: "next", n: Math.min(w.max_frames, state.low + step - buffer.length), buffered: buffer.length });
  }

  function addSprite(node, b64) {
    const img = new Image();
    img.src = "data:image/png;base64," + b64;
    img.decode().then(() => sprites.set(node, img), () => sprites.set(node, null))
      .finally(() => { state.sprites = sprites.size + frames.size; });
  }

  function loadAtlas(url) { // once per atlas: its pages come from the browser's cache after that
    if (!url || url === atlasUrl) return;
    atlasUrl = url;
    fetch(url).then((r) => r.json()).then((doc) => {
      frames.clear();
      pages = doc.textures.map((t) => { const img = new Image(); img.src = t.image; return img; });
      pageReady = pages.map(() => false);
      doc.textures.forEach((t, p) => t.frames.forEach((f) => frames.set(f.filename, [p, f])));
      return Promise.all(pages.map((img, p) => img.decode().then(() => { pageReady[p] = true; })));
    }).then(() => {
      state.atlasReady = performance.now(); state.sprites = sprites.size + frames.size;
      state.atlasBytes = performance.getEntriesByType("resource").filter((e) => e.name.includes("/atlas"))
        .reduce((s, e) => s + (e.transferSize || e.encodedBodySize || 0), 0);
    }, (err) => { state.errors.push(`atlas: ${err}`); note(`could not load the sprites: ${err}`, "error"); });
  }

  function hasSprite(node) {
    const f = frames.get(node);
    return f ? pageReady[f[0]] : sprites.has(node);
  }

  function ready(row) { // every sprite the row shows is decoded
    return row.fish ? row.fish.every((f) => hasSprite(f[0])) : hasSprite(row.node);
  }

  function handle(msg, bytes) {
    if (msg.type === "world") {
      const again = state.world !== null;
      state.world = msg; state.connected = true; attempt = 0;
      state.tank = msg.fish > 0; document.body.classList.toggle("tank", state.tank);
      document.querySelectorAll(".feedk").forEach((el) => { el.textContent = String(msg.feed_k || ""); });
      canvas.width = msg.width; canvas.height = msg.height;
      buffer.length = 0; inflight = false; t0 = null; state.gv = 0; // a new server: its own play list and goal lists
      hud.status.textContent = "connected"; hud.status.className = "";
      loadAtlas(msg.atlas);
      if (again) { // the goals this page had are set again on the new server
        state.reconnects += 1;
        if (state.tank) state.goals.forEach(([x, y]) => send({ type: "goal", x, y, to: "nearest" }));
        else state.goals.forEach(([x, y], k) => send({ type: "goal", x, y, queue: k > 0 }));
        note("reconnected: the server restarted, so the fish starts over");
      }
      pull();
    } else if (msg.type === "frames") {
      for (const [node, b64] of Object.entries(msg.sprites)) addSprite(node, b64);
      buffer.push(...msg.frames);
      const now = performance.now();
      state.replies.push([bytes, msg.frames.length, now]);
      if (state.replies.length > 2000) state.replies.shift();
      state.pulls.push([now, now - inflight]); // [when answered, round trip ms]
      if (state.pulls.length > 200) state.pulls.shift();
      inflight = false;
      pull();
    } else if (msg.type === "goals") {
      state.answered = [msg.gv, msg.goals, state.played]; // the server's answer to the last goal or feed, and when
      setGoals(msg.goals, msg.gv);
    } else if (msg.type === "error") {
      if (msg.request === "next") inflight = false;
      state.errors.push(msg.message);
      note(msg.request === "goal" ? `goal refused: ${msg.message}` : msg.message, "error");
    }
  }

  function connect() {
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    ws = new WebSocket(`${proto}//${location.host}/ws`);
    ws.onmessage = (ev) => { state.wsBytes += ev.data.length; handle(JSON.parse(ev.data), ev.data.length); };
    ws.onclose = () => { // the server went away (or restarts): try again, less often the longer it is gone
      state.connected = false; inflight = false;
      const wait = Math.min(5000, 250 * 2 ** attempt);
      attempt += 1;
      hud.status.textContent = `disconnected: reconnecting in ${(wait / 1000).toFixed(1)} s`;
      hud.status.className = "error";
      setTimeout(connect, wait);
    };
  }

  // Frame clock: frame k of the play list is due at t0 + k / fps. When the next row (or its
  // sprite) is not there yet, the clock waits instead of jumping ahead later.
  function advance(now) {
    const w = state.world;
    if (t0 === null) t0 = now - (state.played * 1000) / w.fps;
    const due = Math.floor(((now - t0) * w.fps) / 1000);
    let moved = false;
    while (state.played < due) {
      const row = buffer[0];
      if (!row || !plateReady || !ready(row)) {
        t0 = now - (state.played * 1000) / w.fps;
        state.stalls += 1;
        if (row) state.spriteStalls += 1;
        break;
      }
      buffer.shift();
      current = row; state.played += 1; moved = true;
      if (row.goals) setGoals(row.goals, row.gv, true);
    }
    if (moved && current.fish) {
      state.fish = current.fish.map(([node, mode, x, y, heading]) => ({ node, mode, x, y, heading }));
      state.frame = current.frame;
    } else if (moved) {
      Object.assign(state, { x: current.x, y: current.y, heading: current.heading_deg, node: current.node,
        mode: current.mode, frame: current.frame });
    }
    return moved;
  }

  function drawLegal() { // the legal area: the rest of the tank dimmed, a dashed black-and-white edge
    const [x0, y0, x1, y1] = state.world.legal;
    ctx.fillStyle = "rgba(0,0,0,0.28)";
    ctx.beginPath(); ctx.rect(0, 0, canvas.width, canvas.height); ctx.rect(x0, y0, x1 - x0, y1 - y0);
    ctx.fill("evenodd");
    ctx.lineWidth = 2; ctx.setLineDash([6, 6]);
    ctx.strokeStyle = "rgba(0,0,0,0.9)"; ctx.strokeRect(x0, y0, x1 - x0, y1 - y0);
    ctx.lineDashOffset = 6; ctx.strokeStyle = "rgba(255,255,255,0.95)"; ctx.strokeRect(x0, y0, x1 - x0, y1 - y0);
    ctx.setLineDash([]); ctx.lineDashOffset = 0;
  }

  function goalMark(gx, gy, label, strong) { // a reach circle, shrunk where it would leave the canvas
    const r = Math.max(4, Math.min(state.world.body_length, gx, gy, canvas.width - gx, canvas.height - gy));
    ctx.strokeStyle = strong ? "rgba(255,230,90,0.95)" : "rgba(255,230,90,0.55)"; ctx.lineWidth = 2;
    ctx.beginPath(); ctx.arc(gx, gy, r, 0, 2 * Math.PI); ctx.stroke();
    ctx.fillStyle = ctx.strokeStyle; ctx.font = "bold 13px sans-serif";
    const width = ctx.measureText(label).width;
    ctx.fillText(label, Math.max(2, Math.min(canvas.width - width - 2, gx + 5)), Math.max(14, gy - 5));
  }

  function drawLine(a, b, strong) {
    ctx.strokeStyle = strong ? "rgba(255,230,90,0.95)" : "rgba(255,230,90,0.55)"; ctx.lineWidth = 2;
    ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.stroke();
  }

  function drawGoals() {
    if (!state.tank) { // the fish's goals in order, each numbered
      let prev = [current.x, current.y];
      state.goals.forEach(([gx, gy], k) => {
        drawLine(prev, [gx, gy], k === 0); goalMark(gx, gy, String(k + 1), k === 0); prev = [gx, gy];
      });
      return;
    }
    // a tank: each fish's way through its own goals in turn; one label per place (goals within two body
    // lengths of its first, as a feed's ring is), naming the fish that go there
    const prev = new Map(), marks = [], reach = 2 * state.world.body_length;
    state.goals.forEach(([gx, gy, fish]) => {
      const f = state.fish[fish], first = !prev.has(fish);
      drawLine(prev.get(fish) || (f ? [f.x, f.y] : [gx, gy]), [gx, gy], first);
      prev.set(fish, [gx, gy]);
      let m = marks.find((q) => Math.hypot(q.x - gx, q.y - gy) <= reach);
      if (!m) marks.push(m = { x: gx, y: gy, fish: [], strong: false, at: [] });
      if (!m.fish.includes(fish + 1)) m.fish.push(fish + 1);
      m.strong = m.strong || first; m.at.push([gx, gy]);
    });
    const n = state.fish.length;
    marks.forEach((m) => {
      m.at.slice(1).forEach(([gx, gy]) => goalMark(gx, gy, "", m.strong));
      goalMark(m.x, m.y, m.fish.length === n && n > 1 ? "all fish" : `fish ${m.fish.sort((a, b) => a - b).join(", ")}`, m.strong);
    });
  }

  function drawFish(x, y, turn, node) {
    const cx = Math.floor(x + 0.5), cy = Math.floor(y + 0.5);
    ctx.save(); ctx.translate(cx, cy);
    if (Math.abs(turn) >= 1e-3) ctx.rotate(-turn * Math.PI / 180); // counter-clockwise on screen: y points down
    const f = frames.get(node);
    if (f) { // the pivot is the fish position: the sprite's centre pixel lands on (cx, cy)
      const [p, a] = f, s = a.spriteSourceSize, src = a.sourceSize;
      ctx.drawImage(pages[p], a.frame.x, a.frame.y, a.frame.w, a.frame.h,
        s.x - (src.w >> 1), s.y - (src.h >> 1), a.frame.w, a.frame.h);
    } else {
      const img = sprites.get(node);
      if (img) ctx.drawImage(img, -(img.width >> 1), -(img.height >> 1));
    }
    ctx.restore();
  }

  function draw() {
    ctx.drawImage(plate, 0, 0);
    drawLegal();
    drawGoals();
    if (current.fish) current.fish.forEach(([node, , x, y, , turn]) => drawFish(x, y, turn, node)); // fish 0 at the bottom
    else drawFish(current.x, current.y, current.rotation_deg || 0, current.node);
  }

  function updateHud(now) {
    if (now - lastHud < 250) return;
    lastHud = now;
    if (state.tank) {
      const nn = state.fish.filter((f) => f.mode === "nn").length;
      hud.mode.textContent = `video ${state.fish.length - nn} · nn ${nn}`;
      hud.mode.className = nn ? "nn" : "video";
    } else {
      hud.mode.textContent = state.mode === "nn" ? "neural network" : state.mode === "video" ? "video loop" : "-";
      hud.mode.className = state.mode || "";
    }
    hud.fps.textContent = state.fps.toFixed(0);
    hud.goals.textContent = !state.goals.length ? "none" : state.tank
      ? `${state.goals.length} open: ` + state.goals.map(([x, y, f]) => `fish ${f + 1} (${x.toFixed(0)}, ${y.toFixed(0)})`).join(" ")
      : state.goals.map(([x, y]) => `(${x.toFixed(0)}, ${y.toFixed(0)})`).join(" ");
    if (now > noteUntil && state.note) { state.note = ""; hud.note.textContent = ""; }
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

  function inside(x, y) {
    const [x0, y0, x1, y1] = state.world.legal;
    return x >= x0 && x <= x1 && y >= y0 && y <= y1;
  }

  function clampToLegal(x, y) {
    const [x0, y0, x1, y1] = state.world.legal;
    return [Math.min(x1, Math.max(x0, x)), Math.min(y1, Math.max(y0, y))];
  }

  function toWorld(e) {
    const r = canvas.getBoundingClientRect();
    return [((e.clientX - r.left) * canvas.width) / r.width, ((e.clientY - r.top) * canvas.height) / r.height];
  }

  function legalPoint(cx, cy, what) { // a point inside the legal area; the page says where it moved one
    const [x, y] = clampToLegal(cx, cy);
    if (Math.hypot(x - cx, y - cy) > 0.5) {
      note(`(${cx.toFixed(0)}, ${cy.toFixed(0)}) is outside the legal area: ${what} moved to its edge at (${x.toFixed(0)}, ${y.toFixed(0)})`);
    }
    return [x, y];
  }

  function feed(cx, cy) { // a tank: the k nearest fish swim to the food
    const [x, y] = legalPoint(cx, cy, "food");
    state.feeds += 1;
    send({ type: "feed", x, y });
  }

  canvas.addEventListener("click", (e) => {
    if (!state.world) return;
    const [x, y] = legalPoint(...toWorld(e), "goal");
    if (state.tank) send({ type: "goal", x, y, to: e.shiftKey ? "all" : "nearest" });
    else send({ type: "goal", x, y, queue: e.shiftKey });
    canvas.focus();
  });
  canvas.addEventListener("mousemove", (e) => { pointer = toWorld(e); });
  canvas.addEventListener("contextmenu", (e) => { // right-click feeds a tank
    if (!state.world || !state.tank) return;
    e.preventDefault();
    feed(...toWorld(e));
    canvas.focus();
  });

  // An arrow sets a goal two body lengths away that way; where a wall is nearer, the direction is
  // turned (the smallest turn first, toward the fish's heading on a tie) until the goal lies inside,
  // so the goal leads along or away from the wall instead of being reached where the fish is.
  function steerGoal(dir) {
    const reach = STEER_BODY_LENGTHS * state.world.body_length, a0 = Math.atan2(dir[1], dir[0]);
    const h = (state.heading || 0) * Math.PI / 180, hv = [Math.cos(h), -Math.sin(h)];
    for (let d = 0; d <= 180; d += 15) {
      const tries = (d === 0 || d === 180 ? [d] : [d, -d]).map((t) => {
        const a = a0 + (t * Math.PI) / 180;
        return { turn: t, goal: [state.x + reach * Math.cos(a), state.y + reach * Math.sin(a)], dot: Math.cos(a) * hv[0] + Math.sin(a) * hv[1] };
      }).filter((c) => inside(c.goal[0], c.goal[1]));
      if (tries.length) return tries.sort((a, b) => b.dot - a.dot)[0];
    }
    return { turn: null, goal: clampToLegal(state.x + dir[0] * reach, state.y + dir[1] * reach) };
  }

  document.addEventListener("keydown", (e) => {
    if (state.world && state.tank) {
      if ((e.key === "f" || e.key === "F") && pointer) feed(...pointer);
      else if (e.key === "Escape") note("in a tank a goal stays until a fish reaches it");
      return;
    }
    if (!state.world || state.x === null) return;
    if (e.key === "Escape") { send({ type: "clear" }); return; }
    const dir = ARROWS[e.key];
    if (!dir) return;
    e.preventDefault();
    const now = performance.now();
    if (now - lastSteer < STEER_EVERY_MS) return; // key repeat would otherwise flood the server
    lastSteer = now;
    const { turn, goal } = steerGoal(dir);
    state.steer = { from: [state.x, state.y], goal, turn };
    if (turn) note(`wall ahead: goal turned ${Math.abs(turn)}° ${turn > 0 ? "clockwise" : "counter-clockwise"} to stay in the legal area`);
    send({ type: "goal", x: goal[0], y: goal[1], queue: false });
  });

  connect();
  requestAnimationFrame(tick);
})();
