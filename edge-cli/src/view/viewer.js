// ivggt view: a small WebGL 1 renderer for one run — points, camera frustums, trajectory,
// an orbit camera, and a frame timeline with the previews. The data is the JSON in
// #ivggt-data. Messages go to the console prefixed "ivggt view:" (progress) or
// "ivggt view error:" (failures); the browser test reads them.
"use strict";
(function () {
  const $ = (id) => document.getElementById(id);
  const fail = (msg) => {
    console.error("ivggt view error: " + msg);
    $("error").textContent = msg;
  };

  let data;
  try {
    data = JSON.parse($("ivggt-data").textContent);
  } catch (e) {
    fail("the page's data does not parse: " + e.message);
    return;
  }
  // Page options in the URL fragment, e.g. view.html#points=0 (cameras only).
  const hash = new URLSearchParams(location.hash.slice(1));
  const showPoints = hash.get("points") !== "0";

  const bytes = (b64) => {
    const s = atob(b64);
    const u = new Uint8Array(s.length);
    for (let i = 0; i < s.length; i++) u[i] = s.charCodeAt(i);
    return u;
  };
  const positions = new Float32Array(bytes(data.positions).buffer);
  const colors = bytes(data.colors);
  const ranks = bytes(data.conf_rank);
  const n = data.points;
  if (positions.length !== 3 * n || colors.length !== 3 * n || ranks.length !== n) {
    fail("the page's point arrays do not match its point count " + n);
    return;
  }
  const frames = data.frames;

  // ---- stats ----
  const stats = [];
  stats.push(frames.length + " frame" + (frames.length === 1 ? "" : "s") +
             (data.height ? " of " + data.width + "×" + data.height : ""));
  stats.push(n.toLocaleString("en") + " point" + (n === 1 ? "" : "s") +
             (data.stride > 1 ? " (one pixel in " + data.stride + ")" : ""));
  stats.push(data.cameras.length + " camera" + (data.cameras.length === 1 ? "" : "s"));
  if (data.status) stats.push("run: " + data.status);
  if (data.model) stats.push("model: " + data.model);
  if (data.coloring === "height") stats.push("coloured by height (no previews)");
  if (frames.length === 0) stats.push("no frame has finished yet");
  $("stats").innerHTML = stats.map((s) => {
    const d = document.createElement("div");
    d.textContent = s;
    return d.outerHTML;
  }).join("");

  // ---- WebGL ----
  const canvas = $("view");
  const gl = canvas.getContext("webgl", { antialias: true, preserveDrawingBuffer: true });
  if (!gl) {
    fail("this browser has no WebGL");
    return;
  }
  const shader = (type, src) => {
    const s = gl.createShader(type);
    gl.shaderSource(s, src);
    gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
    return s;
  };
  const program = (vs, fs) => {
    const p = gl.createProgram();
    gl.attachShader(p, shader(gl.VERTEX_SHADER, vs));
    gl.attachShader(p, shader(gl.FRAGMENT_SHADER, fs));
    gl.linkProgram(p);
    if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(p));
    return p;
  };
  let pointProg, lineProg;
  try {
    // Points below the confidence cut are moved outside the clip volume.
    pointProg = program(
      "attribute vec3 a_pos; attribute vec3 a_col; attribute float a_rank;" +
      "uniform mat4 u_mvp; uniform float u_size; uniform float u_min_rank; varying vec3 v_col;" +
      "void main() { v_col = a_col; gl_PointSize = u_size;" +
      "  gl_Position = a_rank < u_min_rank ? vec4(2.0, 2.0, 2.0, 1.0) : u_mvp * vec4(a_pos, 1.0); }",
      "precision mediump float; varying vec3 v_col; uniform float u_round;" +
      "void main() { if (u_round > 0.5 && length(gl_PointCoord - 0.5) > 0.5) discard;" +
      "  gl_FragColor = vec4(v_col, 1.0); }");
    lineProg = program(
      "attribute vec3 a_pos; uniform mat4 u_mvp; void main() { gl_Position = u_mvp * vec4(a_pos, 1.0); }",
      "precision mediump float; uniform vec3 u_color; void main() { gl_FragColor = vec4(u_color, 1.0); }");
  } catch (e) {
    fail("shader: " + e.message);
    return;
  }
  const buffer = (arr) => {
    const b = gl.createBuffer();
    gl.bindBuffer(gl.ARRAY_BUFFER, b);
    gl.bufferData(gl.ARRAY_BUFFER, arr, gl.STATIC_DRAW);
    return b;
  };
  const posBuf = buffer(positions), colBuf = buffer(colors), rankBuf = buffer(ranks);
  const lineBuf = gl.createBuffer();
  const maxPointSize = gl.getParameter(gl.ALIASED_POINT_SIZE_RANGE)[1];

  // ---- cameras: 8 segments per frustum, then the trajectory ----
  const cams = data.cameras;
  const camIndex = new Map(cams.map((c, i) => [c.frame, i]));
  let lineVerts = 0;
  const buildLines = (size) => {
    const s = size * data.camera_scale;
    const v = [];
    const add = (p) => v.push(p[0], p[1], p[2]);
    for (const c of cams) {
      const k = c.corners.map((d) => [c.center[0] + s * d[0], c.center[1] + s * d[1], c.center[2] + s * d[2]]);
      for (let i = 0; i < 4; i++) {
        add(c.center); add(k[i]);
        add(k[i]); add(k[(i + 1) % 4]);
      }
    }
    for (let i = 0; i + 1 < cams.length; i++) { add(cams[i].center); add(cams[i + 1].center); }
    gl.bindBuffer(gl.ARRAY_BUFFER, lineBuf);
    gl.bufferData(gl.ARRAY_BUFFER, new Float32Array(v), gl.STATIC_DRAW);
    lineVerts = v.length / 3;
  };

  // ---- matrices (column-major, as WebGL takes them) ----
  const mul = (a, b) => {
    const r = new Float32Array(16);
    for (let c = 0; c < 4; c++)
      for (let i = 0; i < 4; i++) {
        let s = 0;
        for (let k = 0; k < 4; k++) s += a[k * 4 + i] * b[c * 4 + k];
        r[c * 4 + i] = s;
      }
    return r;
  };
  const perspective = (fovy, aspect, near, far) => {
    const f = 1 / Math.tan(fovy / 2), nf = 1 / (near - far);
    return new Float32Array([f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) * nf, -1, 0, 0, 2 * far * near * nf, 0]);
  };
  const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
  const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
  const norm = (a) => { const l = Math.hypot(a[0], a[1], a[2]) || 1; return [a[0] / l, a[1] / l, a[2] / l]; };
  const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
  const lookAt = (eye, at, up) => {
    const z = norm(sub(eye, at)), x = norm(cross(up, z)), y = cross(z, x);
    return new Float32Array([x[0], y[0], z[0], 0, x[1], y[1], z[1], 0, x[2], y[2], z[2], 0,
                             -dot(x, eye), -dot(y, eye), -dot(z, eye), 1]);
  };
  // The data is in OpenCV axes (x right, y down, z forward, first camera at the origin);
  // flipping y and z gives GL's (y up, looking down -z), so the first camera looks "in".
  const flip = new Float32Array([1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1]);
  const c0 = data.center;
  // #zoom=K starts K times farther out (e.g. to frame cameras far from the cloud).
  const zoom = Math.max(1e-3, +(hash.get("zoom") || 1)) || 1;
  const home = { target: [c0[0], -c0[1], -c0[2]], yaw: 0, pitch: 0.35, dist: 2.5 * data.radius * zoom };
  const view = { ...home, target: home.target.slice() };

  // ---- controls ----
  const ui = { size: $("size"), conf: $("conf"), cam: $("camsize"), showcams: $("showcams"),
               upto: $("upto"), frame: $("frame") };
  ui.frame.max = Math.max(0, frames.length - 1);
  ui.frame.value = ui.frame.max;
  // The controls' starting values from the fragment, e.g. #conf=50&frame=3&upto=1 (a range
  // input clamps what it is given).
  for (const [key, el] of [["size", ui.size], ["conf", ui.conf], ["camsize", ui.cam], ["frame", ui.frame]])
    if (hash.has(key)) el.value = hash.get(key);
  if (hash.get("upto") === "1") ui.upto.checked = true;
  if (hash.get("cameras") === "0") ui.showcams.checked = false;
  const previews = data.previews;
  const previewFor = (t) => { // the last embedded preview at or before frame t
    let best = null;
    for (const p of previews) if (p.frame <= t) best = p;
    return best || previews[0] || null;
  };

  let dirty = true;
  const redraw = () => { if (!dirty) { dirty = true; requestAnimationFrame(draw); } };
  const labels = () => {
    $("sizeval").textContent = ui.size.value + " px";
    $("confval").textContent = ui.conf.value + "%";
    $("camval").textContent = ui.cam.value;
    const k = +ui.frame.value;
    if (frames.length) {
      const f = frames[k];
      $("framelabel").textContent = "frame " + f.frame + " / " + frames[frames.length - 1].frame;
      $("frameinfo").textContent = "frame " + f.frame + ": " + f.file +
        (camIndex.has(f.frame) ? "" : " (camera not finite)");
      const p = previewFor(f.frame);
      if (p) {
        $("preview").src = p.src;
        $("preview").hidden = false;
        $("previewlegend").hidden = false;
        $("previewlegend").textContent = "preview of frame " + p.frame +
          ": input · depth (turbo: near red, far blue) · confidence (viridis: low dark)";
      }
    } else {
      $("framelabel").textContent = "no frames";
    }
  };
  for (const el of [ui.size, ui.conf, ui.frame, ui.showcams, ui.upto])
    el.addEventListener("input", () => { labels(); redraw(); });
  ui.cam.addEventListener("input", () => { labels(); buildLines(+ui.cam.value); redraw(); });
  const reset = () => { Object.assign(view, home, { target: home.target.slice() }); redraw(); };
  $("reset").addEventListener("click", reset);
  canvas.addEventListener("dblclick", reset);
  let playing = null;
  $("play").addEventListener("click", () => {
    if (playing) { clearInterval(playing); playing = null; $("play").textContent = "play"; return; }
    $("play").textContent = "pause";
    playing = setInterval(() => {
      ui.frame.value = (+ui.frame.value + 1) % (+ui.frame.max + 1);
      labels(); redraw();
    }, 150);
  });

  let drag = null;
  canvas.addEventListener("contextmenu", (e) => e.preventDefault());
  canvas.addEventListener("pointerdown", (e) => {
    drag = { x: e.clientX, y: e.clientY, pan: e.button === 2 || e.shiftKey };
    canvas.setPointerCapture(e.pointerId);
  });
  canvas.addEventListener("pointerup", () => { drag = null; });
  canvas.addEventListener("pointermove", (e) => {
    if (!drag) return;
    const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
    drag.x = e.clientX; drag.y = e.clientY;
    if (drag.pan) {
      const m = eyeBasis(), s = view.dist * 0.0015;
      for (let i = 0; i < 3; i++) view.target[i] += (-dx * m.x[i] + dy * m.y[i]) * s;
    } else {
      view.yaw -= dx * 0.005;
      view.pitch = Math.max(-1.55, Math.min(1.55, view.pitch + dy * 0.005));
    }
    redraw();
  });
  canvas.addEventListener("wheel", (e) => {
    e.preventDefault();
    view.dist *= Math.exp(e.deltaY * 0.001);
    redraw();
  }, { passive: false });

  const eyePos = () => [
    view.target[0] + view.dist * Math.cos(view.pitch) * Math.sin(view.yaw),
    view.target[1] + view.dist * Math.sin(view.pitch),
    view.target[2] + view.dist * Math.cos(view.pitch) * Math.cos(view.yaw)];
  const eyeBasis = () => {
    const z = norm(sub(eyePos(), view.target)), x = norm(cross([0, 1, 0], z));
    return { x, y: cross(z, x) };
  };

  // ---- drawing ----
  const attrib = (prog, name, buf, size, type, normalized) => {
    const loc = gl.getAttribLocation(prog, name);
    gl.bindBuffer(gl.ARRAY_BUFFER, buf);
    gl.enableVertexAttribArray(loc);
    gl.vertexAttribPointer(loc, size, type, normalized, 0, 0);
    return loc;
  };
  function draw() {
    dirty = false;
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(canvas.clientWidth * dpr)), h = Math.max(1, Math.round(canvas.clientHeight * dpr));
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
    gl.viewport(0, 0, w, h);
    gl.clearColor(24 / 255, 24 / 255, 32 / 255, 1);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    gl.enable(gl.DEPTH_TEST);
    const near = Math.max(view.dist * 1e-3, 1e-6), far = 2 * (view.dist + 2 * data.extent);
    const mvp = mul(mul(perspective(0.9, w / h, near, far), lookAt(eyePos(), view.target, [0, 1, 0])), flip);
    const k = +ui.frame.value;
    const count = ui.upto.checked && frames.length ? data.frame_start[k + 1] : n;
    if (showPoints && count > 0) {
      gl.useProgram(pointProg);
      const locs = [attrib(pointProg, "a_pos", posBuf, 3, gl.FLOAT, false),
                    attrib(pointProg, "a_col", colBuf, 3, gl.UNSIGNED_BYTE, true),
                    attrib(pointProg, "a_rank", rankBuf, 1, gl.UNSIGNED_BYTE, false)];
      gl.uniformMatrix4fv(gl.getUniformLocation(pointProg, "u_mvp"), false, mvp);
      const size = Math.min(+ui.size.value * dpr, maxPointSize);
      gl.uniform1f(gl.getUniformLocation(pointProg, "u_size"), size);
      gl.uniform1f(gl.getUniformLocation(pointProg, "u_round"), size > 2.5 ? 1 : 0);
      // Rank r is the share of points at or below this one's confidence, in 255ths.
      gl.uniform1f(gl.getUniformLocation(pointProg, "u_min_rank"), Math.ceil(+ui.conf.value * 2.55));
      gl.drawArrays(gl.POINTS, 0, count);
      for (const l of locs) gl.disableVertexAttribArray(l);
    }
    if (ui.showcams.checked && lineVerts > 0) {
      gl.useProgram(lineProg);
      const loc = attrib(lineProg, "a_pos", lineBuf, 3, gl.FLOAT, false);
      gl.uniformMatrix4fv(gl.getUniformLocation(lineProg, "u_mvp"), false, mvp);
      const color = gl.getUniformLocation(lineProg, "u_color");
      gl.uniform3f(color, 0.45, 0.6, 0.95);
      gl.drawArrays(gl.LINES, 0, lineVerts);
      if (frames.length && camIndex.has(frames[k].frame)) {
        gl.disable(gl.DEPTH_TEST);
        gl.uniform3f(color, 1.0, 0.6, 0.1);
        gl.drawArrays(gl.LINES, 16 * camIndex.get(frames[k].frame), 16);
      }
      gl.disableVertexAttribArray(loc);
    }
  }

  buildLines(+ui.cam.value);
  labels();
  draw();
  const err = gl.getError();
  if (err !== gl.NO_ERROR) {
    fail("WebGL error 0x" + err.toString(16) + " while drawing");
    return;
  }
  window.addEventListener("resize", redraw);
  console.log("ivggt view: drew " + (showPoints ? n : 0) + " points, " + cams.length +
              " cameras, " + frames.length + " frames");
})();
