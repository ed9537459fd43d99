/* posealign_jax run report: side-by-side WebGL viewers of a source and a deformed mesh with one shared orbit camera.
 *
 * Written for file:// pages: no fetch, no modules, no third-party code. Mesh data comes from classic <script> files
 * (written by pipeline/_report.py) that register base64 little-endian typed arrays in window.POSEALIGN_MESHES:
 *
 *   POSEALIGN_MESHES[key] = {vertices: n, faces: m, v: base64 float32 (n, 3) positions in the file's frame,
 *                            f: base64 (m, 3) vertex indices, index: "uint16" | "uint32" (their type),
 *                            or f: null, faces_of: the key of an earlier record whose faces (and index type) it shares}
 *
 * A viewer (<div class="viewer">) holds two views (<div class="view" data-mesh-key data-mesh-script>), each with a
 * canvas. Viewers are lazy: the WebGL contexts are created and the mesh scripts loaded only when the viewer scrolls
 * near the view (IntersectionObserver), and at most MAX_LIVE viewers hold contexts at once (browsers cap live WebGL
 * contexts at ~16): the least recently started one out of view is released (its contexts lost, its canvases
 * replaced) and restarted when it comes back (or is clicked: also after the browser took a context away).
 *
 * Camera: one orbit state per viewer, {azimuth, elevation, zoom} in degrees; dragging either view, the wheel and the
 * arrow keys change it and both views redraw. Azimuth 0 looks at the mesh's front (+z in the y-up frame),
 * elevation is above the horizon, as in renders.png. Both views share one frame: centred on the source's bounding
 * box, a sphere holding both meshes fills the view, so a size change shows. The up axis and the side axis of the
 * file's frame come from the viewer's data-up / data-side ("x,y,z" unit vectors).
 *
 * State for tests and scripts: each viewer's data-state is "idle", "loading", "ready" or "error" (data-error says
 * why); each canvas's data-azimuth / data-elevation / data-draws are the camera it last drew with and its draw count.
 * window.POSEALIGN_REPORT.viewers lists the viewers' states.
 */
(function () {
  "use strict";

  var MESHES = (window.POSEALIGN_MESHES = window.POSEALIGN_MESHES || {});
  var MAX_LIVE = 6;
  var FOV_DEG = 40, MARGIN = 1.1;
  var START = { azimuth: 30, elevation: 20, zoom: 1 };
  var DEG_PER_PX = 0.5;
  var BACKGROUND = [0.96, 0.96, 0.95];

  var scripts = {};
  var viewers = [];
  var live = [];

  function loadScript(src) {
    if (!scripts[src]) {
      scripts[src] = new Promise(function (resolve, reject) {
        var s = document.createElement("script");
        s.src = src;
        s.async = true;
        s.onload = function () { resolve(); };
        s.onerror = function () { reject(new Error("cannot load " + src)); };
        document.head.appendChild(s);
      });
    }
    return scripts[src];
  }

  function decode(b64, Type) {
    var bin = atob(b64), n = bin.length, bytes = new Uint8Array(n);
    for (var i = 0; i < n; i++) bytes[i] = bin.charCodeAt(i);
    return new Type(bytes.buffer);
  }

  /* The decoded arrays of MESHES[key] (cached on the record; its base64 text is dropped). */
  function arrays(key) {
    var m = MESHES[key];
    if (!m) throw new Error("mesh " + key + " is not defined by its script");
    if (!m.positions) {
      m.positions = decode(m.v, Float32Array);
      m.v = null;
      if (m.f) {
        m.indices = decode(m.f, m.index === "uint32" ? Uint32Array : Uint16Array);
        m.f = null;
      }
    }
    if (!m.indices) {
      var shared = arrays(m.faces_of);
      m.indices = shared.indices;
      m.index = shared.index;
    }
    if (m.positions.length !== 3 * m.vertices || m.indices.length !== 3 * m.faces) {
      throw new Error("mesh " + key + " has " + m.positions.length / 3 + " vertices and " + m.indices.length / 3 +
                      " faces, its record says " + m.vertices + " and " + m.faces);
    }
    return m;
  }

  function vec(text, fallback) {
    var p = (text || "").split(",").map(Number);
    return p.length === 3 && p.every(isFinite) ? p : fallback;
  }

  function cross(a, b) { return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]; }
  function dot(a, b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }
  function norm(a) { var l = Math.sqrt(dot(a, a)) || 1; return [a[0] / l, a[1] / l, a[2] / l]; }

  /* Column-major view matrix of a camera at eye looking at target with the given up. */
  function lookAt(eye, target, up) {
    var z = norm([eye[0] - target[0], eye[1] - target[1], eye[2] - target[2]]);
    var x = norm(cross(up, z)), y = cross(z, x);
    return new Float32Array([x[0], y[0], z[0], 0, x[1], y[1], z[1], 0, x[2], y[2], z[2], 0,
                             -dot(x, eye), -dot(y, eye), -dot(z, eye), 1]);
  }

  function perspective(fovDeg, aspect, near, far) {
    var f = 1 / Math.tan(fovDeg * Math.PI / 360), nf = 1 / (near - far);
    return new Float32Array([f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) * nf, -1, 0, 0, 2 * far * near * nf, 0]);
  }

  var SHADERS = {
    2: ["#version 300 es\nin vec3 position; uniform mat4 view, proj; out vec3 eyePos;\n" +
        "void main() { vec4 p = view * vec4(position, 1.0); eyePos = p.xyz; gl_Position = proj * p; }",
        "#version 300 es\nprecision highp float; in vec3 eyePos; out vec4 color;\n" +
        "void main() { color = vec4(shade(eyePos), 1.0); }"],
    1: ["attribute vec3 position; uniform mat4 view, proj; varying vec3 eyePos;\n" +
        "void main() { vec4 p = view * vec4(position, 1.0); eyePos = p.xyz; gl_Position = proj * p; }",
        "#extension GL_OES_standard_derivatives : enable\nprecision highp float; varying vec3 eyePos;\n" +
        "void main() { gl_FragColor = vec4(shade(eyePos), 1.0); }"]
  };
  /* Flat shading: the face normal from screen-space derivatives (it faces the camera: both sides are lit), a key
     light above the camera's left and a fill light, grey. */
  var SHADE = "vec3 shade(vec3 p) { vec3 n = normalize(cross(dFdx(p), dFdy(p)));\n" +
              "  float key = max(dot(n, normalize(vec3(-0.35, 0.55, 0.75))), 0.0);\n" +
              "  float fill = max(dot(n, normalize(vec3(0.6, -0.2, 0.75))), 0.0);\n" +
              "  return vec3(0.18 + 0.62 * key + 0.18 * fill) * vec3(0.86, 0.86, 0.88); }\n";

  function compile(gl, version) {
    var src = SHADERS[version], prog = gl.createProgram();
    [[gl.VERTEX_SHADER, src[0]], [gl.FRAGMENT_SHADER, src[1]]].forEach(function (pair, i) {
      var text = pair[1];
      if (i === 1) { // the shading function goes after the header lines (#version / #extension / precision)
        var cut = text.indexOf("void main");
        text = text.slice(0, cut) + SHADE + text.slice(cut);
      }
      var sh = gl.createShader(pair[0]);
      gl.shaderSource(sh, text);
      gl.compileShader(sh);
      if (!gl.getShaderParameter(sh, gl.COMPILE_STATUS)) throw new Error("shader: " + gl.getShaderInfoLog(sh));
      gl.attachShader(prog, sh);
    });
    gl.bindAttribLocation(prog, 0, "position");
    gl.linkProgram(prog);
    if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) throw new Error("shader link: " + gl.getProgramInfoLog(prog));
    return prog;
  }

  /* A WebGL context on canvas with the mesh uploaded; throws where WebGL (or 32-bit indices) is unavailable.
     onLost: called when the browser takes the context away (not when stop() gives it back). */
  function setupGL(canvas, mesh, onLost) {
    var opts = { antialias: true, alpha: false, depth: true };
    var gl = canvas.getContext("webgl2", opts), version = 2;
    if (!gl) {
      gl = canvas.getContext("webgl", opts) || canvas.getContext("experimental-webgl", opts);
      version = 1;
      if (!gl) throw new Error("WebGL is not available in this browser");
      if (!gl.getExtension("OES_standard_derivatives")) throw new Error("WebGL lacks OES_standard_derivatives");
      if (mesh.index === "uint32" && !gl.getExtension("OES_element_index_uint")) {
        throw new Error("WebGL lacks 32-bit indices (OES_element_index_uint) for this mesh");
      }
    }
    var prog = compile(gl, version);
    var vbo = gl.createBuffer();
    gl.bindBuffer(gl.ARRAY_BUFFER, vbo);
    gl.bufferData(gl.ARRAY_BUFFER, mesh.positions, gl.STATIC_DRAW);
    var ibo = gl.createBuffer();
    gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, ibo);
    gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, mesh.indices, gl.STATIC_DRAW);
    gl.enableVertexAttribArray(0);
    gl.vertexAttribPointer(0, 3, gl.FLOAT, false, 0, 0);
    gl.enable(gl.DEPTH_TEST);
    gl.disable(gl.CULL_FACE);
    var side = {
      gl: gl, prog: prog, count: 3 * mesh.faces, released: false,
      type: mesh.index === "uint32" ? gl.UNSIGNED_INT : gl.UNSIGNED_SHORT,
      uView: gl.getUniformLocation(prog, "view"), uProj: gl.getUniformLocation(prog, "proj")
    };
    canvas.addEventListener("webglcontextlost", function (e) {
      if (side.released) return;
      e.preventDefault();
      onLost();
    });
    return side;
  }

  /* Centre (the source's bounding-box centre) and radius (of a sphere about it holding every vertex of every mesh). */
  function frame(meshes) {
    var P = meshes[0].positions, lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
    for (var i = 0; i < P.length; i += 3) {
      for (var k = 0; k < 3; k++) { lo[k] = Math.min(lo[k], P[i + k]); hi[k] = Math.max(hi[k], P[i + k]); }
    }
    var c = [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, (lo[2] + hi[2]) / 2], r2 = 0;
    meshes.forEach(function (m) {
      var Q = m.positions;
      for (var i = 0; i < Q.length; i += 3) {
        var dx = Q[i] - c[0], dy = Q[i + 1] - c[1], dz = Q[i + 2] - c[2];
        r2 = Math.max(r2, dx * dx + dy * dy + dz * dz);
      }
    });
    return { center: c, radius: Math.max(Math.sqrt(r2), 1e-6) };
  }

  function Viewer(el) {
    this.el = el;
    this.views = Array.prototype.slice.call(el.querySelectorAll(".view"));
    this.up = vec(el.getAttribute("data-up"), [0, 1, 0]);
    this.side = vec(el.getAttribute("data-side"), [1, 0, 0]);
    this.front = cross(this.side, this.up);
    this.camera = { azimuth: START.azimuth, elevation: START.elevation, zoom: START.zoom };
    this.sides = null;
    this.visible = false;
    this.pending = false;
    this.setState("idle");
    var self = this;
    this.views.forEach(function (view) { self.listen(view); });
  }

  Viewer.prototype.setState = function (state, error) {
    this.state = state;
    this.el.setAttribute("data-state", state);
    var note = this.el.querySelector(".viewer-note");
    if (error) {
      this.el.setAttribute("data-error", error);
      if (note) note.textContent = "viewer: " + error;
    }
  };

  Viewer.prototype.start = function () {
    if (this.state !== "idle") return;
    var self = this;
    this.setState("loading");
    var chain = Promise.resolve();
    this.views.forEach(function (view) {  // in order: a view may share the faces of an earlier one (the source)
      var src = view.getAttribute("data-mesh-script");
      if (src) chain = chain.then(function () { return loadScript(src); });
    });
    chain.then(function () {
      if (self.state !== "loading") return;  // released while loading
      var meshes = self.views.map(function (view) {
        var key = view.getAttribute("data-mesh-key");
        return key ? arrays(key) : null;
      });
      var present = meshes.filter(Boolean);
      if (!present.length) throw new Error("no mesh to show");
      self.frame = frame(present);
      self.sides = self.views.map(function (view, i) {
        if (!meshes[i]) return null;
        // lost (e.g. too many contexts in other tabs): idle again, restarted by a click or the next scroll into view
        return setupGL(view.querySelector("canvas"), meshes[i], function () { self.stop(); });
      });
      live.push(self);
      self.setState("ready");
      self.redraw();
      release();
    }).catch(function (err) {
      self.setState("error", err && err.message ? err.message : String(err));
    });
  };

  /* Lose the contexts and replace the canvases: the viewer starts again when it is next in view. */
  Viewer.prototype.stop = function () {
    var self = this;
    (this.sides || []).forEach(function (side, i) {
      if (!side) return;
      side.released = true;
      var ext = side.gl.getExtension("WEBGL_lose_context");
      if (ext) ext.loseContext();
      var old = self.views[i].querySelector("canvas"), fresh = old.cloneNode(false);
      fresh.removeAttribute("data-draws");
      old.parentNode.replaceChild(fresh, old);
    });
    this.sides = null;
    var at = live.indexOf(this);
    if (at >= 0) live.splice(at, 1);
    this.setState("idle");
  };

  Viewer.prototype.redraw = function () {
    if (this.pending || this.state !== "ready") return;
    this.pending = true;
    var self = this;
    requestAnimationFrame(function () { self.pending = false; self.draw(); });
  };

  Viewer.prototype.draw = function () {
    if (this.state !== "ready") return;
    var cam = this.camera, az = cam.azimuth * Math.PI / 180, el = cam.elevation * Math.PI / 180;
    var c = this.frame.center, distance = cam.zoom * MARGIN * this.frame.radius / Math.sin(FOV_DEG * Math.PI / 360);
    var d = [0, 1, 2].map(function (k) {
      return Math.cos(el) * Math.sin(az) * this.side[k] + Math.sin(el) * this.up[k] + Math.cos(el) * Math.cos(az) * this.front[k];
    }, this);
    var eye = [c[0] + distance * d[0], c[1] + distance * d[1], c[2] + distance * d[2]];
    var view = lookAt(eye, c, Math.abs(cam.elevation) > 89.9 ? this.front : this.up);
    var near = Math.max(distance - 2 * this.frame.radius, distance * 0.01), far = distance + 2 * this.frame.radius;
    var self = this;
    this.sides.forEach(function (side, i) {
      if (!side) return;
      var canvas = self.views[i].querySelector("canvas"), ratio = window.devicePixelRatio || 1;
      var w = Math.max(1, Math.round(canvas.clientWidth * ratio)), h = Math.max(1, Math.round(canvas.clientHeight * ratio));
      if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
      var gl = side.gl;
      gl.viewport(0, 0, w, h);
      gl.clearColor(BACKGROUND[0], BACKGROUND[1], BACKGROUND[2], 1);
      gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
      gl.useProgram(side.prog);
      gl.uniformMatrix4fv(side.uView, false, view);
      gl.uniformMatrix4fv(side.uProj, false, perspective(FOV_DEG, w / h, near, far));
      gl.drawElements(gl.TRIANGLES, side.count, side.type, 0);
      canvas.setAttribute("data-azimuth", cam.azimuth.toFixed(3));
      canvas.setAttribute("data-elevation", cam.elevation.toFixed(3));
      canvas.setAttribute("data-draws", String(Number(canvas.getAttribute("data-draws") || 0) + 1));
    });
    this.el.setAttribute("data-azimuth", cam.azimuth.toFixed(3));
    this.el.setAttribute("data-elevation", cam.elevation.toFixed(3));
  };

  Viewer.prototype.turn = function (dAzimuth, dElevation) {
    var cam = this.camera;
    cam.azimuth = ((cam.azimuth + dAzimuth) % 360 + 360) % 360;
    cam.elevation = Math.max(-89, Math.min(89, cam.elevation + dElevation));
    this.redraw();
  };

  Viewer.prototype.listen = function (view) {
    var self = this, drag = null;
    view.addEventListener("pointerdown", function (e) {
      if (e.button !== 0) return;
      if (self.state === "idle") self.start();
      drag = { id: e.pointerId, x: e.clientX, y: e.clientY };
      if (view.setPointerCapture) view.setPointerCapture(e.pointerId);
      e.preventDefault();
    });
    view.addEventListener("pointermove", function (e) {
      if (!drag || e.pointerId !== drag.id) return;
      self.turn(-(e.clientX - drag.x) * DEG_PER_PX, (e.clientY - drag.y) * DEG_PER_PX);
      drag.x = e.clientX;
      drag.y = e.clientY;
    });
    function end(e) { if (drag && e.pointerId === drag.id) drag = null; }
    view.addEventListener("pointerup", end);
    view.addEventListener("pointercancel", end);
    view.addEventListener("wheel", function (e) {
      if (self.state !== "ready") return;
      e.preventDefault();
      self.camera.zoom = Math.max(0.3, Math.min(4, self.camera.zoom * Math.exp(e.deltaY * 0.001)));
      self.redraw();
    }, { passive: false });
    view.addEventListener("dblclick", function () {
      self.camera = { azimuth: START.azimuth, elevation: START.elevation, zoom: START.zoom };
      self.redraw();
    });
    view.addEventListener("keydown", function (e) {
      var step = { ArrowLeft: [-10, 0], ArrowRight: [10, 0], ArrowUp: [0, 10], ArrowDown: [0, -10] }[e.key];
      if (step) { self.turn(step[0], step[1]); e.preventDefault(); }
    });
  };

  /* Keep at most MAX_LIVE viewers with contexts: release the oldest ones out of view. */
  function release() {
    for (var i = 0; live.length > MAX_LIVE && i < live.length;) {
      if (!live[i].visible) live[i].stop();
      else i++;
    }
  }

  function init() {
    var els = document.querySelectorAll(".viewer");
    for (var i = 0; i < els.length; i++) viewers.push(new Viewer(els[i]));
    if (!("IntersectionObserver" in window)) {
      viewers.forEach(function (v) { v.visible = true; v.start(); });
    } else {
      var byEl = new Map(viewers.map(function (v) { return [v.el, v]; }));
      var observer = new IntersectionObserver(function (entries) {
        entries.forEach(function (entry) {
          var v = byEl.get(entry.target);
          v.visible = entry.isIntersecting;
          if (v.visible) v.start();
        });
        release();
      }, { rootMargin: "200px 0px" });
      viewers.forEach(function (v) { observer.observe(v.el); });
    }
    window.addEventListener("resize", function () { live.forEach(function (v) { v.redraw(); }); });
  }

  window.POSEALIGN_REPORT = {
    viewers: viewers,
    live: function () { return live.length; },
    maxLive: MAX_LIVE
  };
  if (document.readyState === "loading") document.addEventListener("DOMContentLoaded", init);
  else init();
})();
