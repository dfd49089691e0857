// fishflow bundle player: steers the fish toward a click with the bundle's policy tables, no server.
// The same rules as fishflow.core.bundle.TableClient (the Python reference). World coordinates: x right,
// y down, pixels; angles: degrees counter-clockwise on screen, 0 = +x.
"use strict";
(() => {
  const read = (id) => JSON.parse(document.getElementById(id).textContent);
  const manifest = read("fishflow-manifest"), atlas = read("fishflow-atlas");
  const graph = read("fishflow-graph"), policy = read("fishflow-policy");
  const canvas = document.getElementById("tank");
  const ctx = canvas.getContext("2d");
  const hud = Object.fromEntries(["mode", "fps", "goal", "status"].map((id) => [id, document.getElementById(id)]));
  const src = manifest.source, legal = manifest.legal, body = src.body_length_px, fps = src.fps;
  const K = policy.directions, W = policy.bin_width_deg, SWIM = policy.swim, MIN_SWIM = 8;

  const nodes = graph.nodes, links = graph.links;
  const pos = new Map(nodes.map((n, k) => [n.id, k]));
  const out = nodes.map(() => []);
  for (const e of links) out[pos.get(e.source)].push(e);
  const db = nodes.map((n, k) => [n, k]).filter(([n]) => n.kind === "db").map(([, k]) => k);
  const frames = new Map(); // node id -> [page image, atlas frame]
  const pages = atlas.textures.map((t) => { const img = new Image(); img.src = t.image; return img; });
  atlas.textures.forEach((t, p) => t.frames.forEach((f) => frames.set(f.filename, [p, f])));
  const plate = new Image();
  plate.src = manifest.files.plate;

  const state = window.fishflowBundle = {
    ready: false, x: 0, y: 0, heading: 0, node: null, mode: null, goal: null, reached: 0, played: 0,
    drawn: 0, fps: 0, playFps: 0, seams: 0, swims: 0, wall: 0, errors: [], tickMs: [],
  };

  const rad = (d) => (d * Math.PI) / 180;
  const angleDiff = (a, b) => { const d = ((((a - b + 180) % 360) + 360) % 360) - 180; return d === -180 ? 180 : d; };
  const bearing = (dx, dy) => ((((Math.atan2(-dy, dx) * 180) / Math.PI) % 360) + 360) % 360;
  const inside = ([x, y]) => x >= legal[0] && x <= legal[2] && y >= legal[1] && y <= legal[3];
  const clamp = ([x, y]) => [Math.min(legal[2], Math.max(legal[0], x)), Math.min(legal[3], Math.max(legal[1], y))];

  // the fish: node k, position, world heading H; frames swum since it left the graph, and how many it must
  let k = pos.get(manifest.start.node), xy = [manifest.start.x, manifest.start.y], H = nodes[k].heading_deg;
  let swum = 0, forced = 0;

  function vOf(t, p) {
    const k0 = Math.floor(p), f = p - k0, row = policy.cost_to_go[t];
    return (1 - f) * row[((k0 % K) + K) % K] + f * row[(((k0 + 1) % K) + K) % K];
  }

  function q(e, b) { // Q of link e in bin b, from the tables (policy.cost)
    const u = nodes[pos.get(e.source)];
    let prog = 0, p = b;
    if (e.kind !== "gateway") {
      const a = rad(u.heading_deg + b * W);
      prog = u.dx * Math.cos(a) - u.dy * Math.sin(a);
      p = b - e.turn_deg / W;
    }
    return e.cost - (policy.progress_weight * prog) / policy.speed_px + policy.gamma * vOf(pos.get(e.target), p);
  }

  function move(e) { // where the video step e leaves the fish, and its rotation after the step
    const u = nodes[k], theta = H - u.heading_deg, c = Math.cos(rad(theta)), s = Math.sin(rad(theta));
    return [[xy[0] + u.dx * c + u.dy * s, xy[1] + u.dy * c - u.dx * s], theta + e.rot];
  }

  function goTo(t) { k = t; }

  function stepVideo(b) {
    let e = links[policy.best_edge[k][b]], how = "table";
    if (e.kind !== "gateway" && !inside(move(e)[0])) {
      const ok = out[k].filter((x) => x.kind === "gateway" || inside(move(x)[0]));
      ok.sort((a1, a2) => q(a1, b) - q(a2, b));
      e = ok.length ? ok[0] : null; how = "wall";
      state.wall += 1;
    }
    if (e === null && !db.length) { // nowhere off the graph either: the table's edge, held at the wall
      e = links[policy.best_edge[k][b]];
      const [to, theta] = move(e);
      goTo(pos.get(e.target)); xy = clamp(to);
      H = (((nodes[k].heading_deg + theta) % 360) + 360) % 360;
      return e.kind === "jump";
    }
    if (e === null) { // no edge stays inside: the database image nearest the heading, turned to it
      let bestK = db[0], gap = Infinity;
      for (const d of db) { const g = Math.abs(angleDiff(nodes[d].heading_deg, H)); if (g < gap) { gap = g; bestK = d; } }
      goTo(bestK); swum = 0; forced = MIN_SWIM;
      return true;
    }
    if (e.kind === "gateway") {
      goTo(pos.get(e.target)); swum = 0; forced = how === "table" ? 0 : MIN_SWIM;
      return true;
    }
    const [to, theta] = move(e);
    goTo(pos.get(e.target)); xy = to;
    H = (((nodes[k].heading_deg + theta) % 360) + 360) % 360;
    return e.kind === "jump";
  }

  function stepSwim(rho, b) {
    const e = policy.best_edge[k][b];
    if (e !== SWIM && swum >= forced) { goTo(pos.get(links[e].target)); swum = 0; return true; }
    const tr = policy.turn_rate_deg;
    H = (((H + Math.min(tr, Math.max(-tr, rho))) % 360) + 360) % 360;
    xy = clamp([xy[0] + policy.speed_px * Math.cos(rad(H)), xy[1] - policy.speed_px * Math.sin(rad(H))]);
    swum += 1; state.swims += 1;
    return false;
  }

  function target() { // the goal, or with none the centre of the legal area
    return state.goal || [(legal[0] + legal[2]) / 2, (legal[1] + legal[3]) / 2];
  }

  function step() { // one frame of play
    const [gx, gy] = target();
    const rho = angleDiff(bearing(gx - xy[0], gy - xy[1]), H);
    const b = ((Math.floor(rho / W + 0.5) % K) + K) % K;
    let seam;
    if (!state.goal && nodes[k].kind === "video") { // no goal: the source plays on while it can
      const on = out[k].find((e) => e.kind === "play" && inside(move(e)[0]));
      if (on) {
        const [to, theta] = move(on);
        goTo(pos.get(on.target)); xy = to; H = (((nodes[k].heading_deg + theta) % 360) + 360) % 360;
        seam = false;
      } else seam = stepVideo(b);
    } else seam = nodes[k].kind === "video" ? stepVideo(b) : stepSwim(rho, b);
    state.seams += seam ? 1 : 0;
    state.played += 1;
    if (state.goal && Math.hypot(state.goal[0] - xy[0], state.goal[1] - xy[1]) <= body) {
      state.goal = null; state.reached += 1;
    }
    Object.assign(state, { x: xy[0], y: xy[1], heading: H, node: nodes[k].id, mode: nodes[k].kind === "video" ? "video" : "nn" });
  }

  function draw() {
    ctx.drawImage(plate, 0, 0);
    const [x0, y0, x1, y1] = legal;
    ctx.lineWidth = 2; ctx.setLineDash([6, 4]);
    ctx.strokeStyle = "rgba(0,0,0,0.85)"; ctx.strokeRect(x0, y0, x1 - x0, y1 - y0);
    ctx.lineDashOffset = 5; ctx.strokeStyle = "rgba(255,255,255,0.95)"; ctx.strokeRect(x0, y0, x1 - x0, y1 - y0);
    ctx.setLineDash([]); ctx.lineDashOffset = 0;
    if (state.goal) {
      const [gx, gy] = state.goal;
      const r = Math.max(4, Math.min(body, gx, gy, canvas.width - gx, canvas.height - gy)); // kept on the canvas
      ctx.strokeStyle = "rgba(255,230,90,0.95)"; ctx.lineWidth = 2;
      ctx.beginPath(); ctx.arc(gx, gy, r, 0, 2 * Math.PI); ctx.stroke();
      ctx.beginPath(); ctx.moveTo(gx - 5, gy); ctx.lineTo(gx + 5, gy); ctx.moveTo(gx, gy - 5); ctx.lineTo(gx, gy + 5); ctx.stroke();
    }
    const [p, f] = frames.get(nodes[k].id);
    const rot = angleDiff(H, nodes[k].heading_deg);
    // the pivot (the fish position) is the centre of the sprite's centre pixel: pixel (i, j) spans [i, i + 1)
    const ox = f.spriteSourceSize.x - f.pivot.x * f.sourceSize.w, oy = f.spriteSourceSize.y - f.pivot.y * f.sourceSize.h;
    ctx.save(); ctx.translate(xy[0] + 0.5, xy[1] + 0.5); ctx.rotate(-rad(rot));
    ctx.drawImage(pages[p], f.frame.x, f.frame.y, f.frame.w, f.frame.h, ox, oy, f.frame.w, f.frame.h);
    ctx.restore();
  }

  const drawTimes = [], playTimes = [];
  let t0 = null, lastHud = 0;
  function tick(now) {
    if (!state.ready) { requestAnimationFrame(tick); return; }
    const t = performance.now();
    if (t0 === null) t0 = now;
    const due = Math.floor(((now - t0) * fps) / 1000);
    while (state.played < due) { step(); playTimes.push(now); }
    draw();
    state.drawn += 1; drawTimes.push(now);
    while (drawTimes[0] <= now - 1000) drawTimes.shift();
    while (playTimes.length && playTimes[0] <= now - 1000) playTimes.shift();
    state.fps = drawTimes.length; state.playFps = playTimes.length;
    state.tickMs.push(performance.now() - t); if (state.tickMs.length > 300) state.tickMs.shift();
    if (now - lastHud > 250) {
      lastHud = now;
      hud.mode.textContent = state.mode === "nn" ? "neural network" : "video";
      hud.mode.className = state.mode;
      hud.fps.textContent = `${state.playFps} fish, ${state.fps} drawn`;
      hud.goal.textContent = state.goal ? `(${state.goal[0].toFixed(0)}, ${state.goal[1].toFixed(0)})` : `none (${state.reached} reached)`;
    }
    requestAnimationFrame(tick);
  }

  canvas.addEventListener("click", (ev) => {
    const r = canvas.getBoundingClientRect();
    const raw = [((ev.clientX - r.left) * canvas.width) / r.width, ((ev.clientY - r.top) * canvas.height) / r.height];
    const g = clamp(raw);
    state.goal = g;
    const moved = Math.hypot(g[0] - raw[0], g[1] - raw[1]) > 0.5;
    hud.status.textContent = moved ? `outside the legal area: goal moved to its edge (${g[0].toFixed(0)}, ${g[1].toFixed(0)})` : "steering to the goal";
    hud.status.className = moved ? "note" : "";
    canvas.focus();
  });

  Promise.all([plate, ...pages].map((img) => img.decode())).then(() => {
    canvas.width = src.width; canvas.height = src.height;
    state.ready = true;
    Object.assign(state, { x: xy[0], y: xy[1], heading: H, node: nodes[k].id, mode: nodes[k].kind === "video" ? "video" : "nn" });
    hud.status.textContent = `${nodes.length} nodes, ${links.length} links, ${K} directions: click to set a goal`;
  }, (err) => {
    state.errors.push(String(err));
    hud.status.textContent = `could not load the atlas or the plate: ${err}`; hud.status.className = "error";
  });
  requestAnimationFrame(tick);
})();
