// The DriveMamba live viewer: polls the server once a second and draws what it keeps of each
// stream's last frame (server/app.py's viewer routes). No dependencies; works offline.
//
// The DOM says what it drew, for people and tests alike: body[data-updates] counts the polls
// that succeeded, #streams[data-count] the streams listed, #bev[data-boxes] the detections drawn
// (those at or above the page's threshold), #cameras[data-boxes] the boxes projected into the
// cameras (a box seen by two cameras counts twice), #detail[data-frame-index] the frame shown.
"use strict";

(() => {
  const POLL_MS = 1000;
  const NEAR_M = 0.1; // box edges are clipped at this camera depth
  const EGO_WL = [1.9, 4.8]; // the ego's footprint, metres (core/vocabulary.py's EGO_SIZE_WLH)
  const CAMERA_LAYOUT = ["CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"];
  const CLASS_COLOURS = {
    car: "#ff9f1c", truck: "#e71d36", construction_vehicle: "#b5838d", bus: "#f72585", trailer: "#9d4edd",
    barrier: "#adb5bd", motorcycle: "#4cc9f0", bicycle: "#4895ef", pedestrian: "#06d6a0", traffic_cone: "#ffd60a",
  };
  const MAP_COLOURS = { divider: "#ffb703", ped_crossing: "#8ecae6", boundary: "#ef476f" };
  const STAGES = ["decode", "queue", "inference", "postprocess"];

  const $ = (id) => document.getElementById(id);
  const params = new URLSearchParams(location.search);
  let token = params.get("token") || sessionStorage.getItem("drivemamba.token") || "";
  if (params.has("token")) {
    // keep it for this tab's session and out of the address bar and the history
    sessionStorage.setItem("drivemamba.token", token);
    params.delete("token");
    const rest = params.toString();
    history.replaceState(null, "", location.pathname + (rest ? "?" + rest : "") + location.hash);
  }
  let threshold = params.has("threshold") ? clamp(parseFloat(params.get("threshold")), 0, 1) : null;
  let selected = params.get("stream");
  let model = null;
  let updates = 0;
  let shown = null; // {stream, etag, last, images: {camera: ImageBitmap}}
  let cameraCanvases = {};

  function clamp(x, lo, hi) {
    return Number.isFinite(x) ? Math.min(hi, Math.max(lo, x)) : lo;
  }

  function colour(table, label) {
    if (table[label]) return table[label];
    let h = 0;
    for (const c of label) h = (h * 31 + c.charCodeAt(0)) % 360;
    return `hsl(${h}, 70%, 60%)`;
  }

  // --- the server -------------------------------------------------------------------------

  async function api(path, headers = {}) {
    const all = Object.assign({}, headers);
    if (token) all.Authorization = "Bearer " + token;
    const response = await fetch(path, { cache: "no-store", headers: all });
    if (response.status === 401) {
      $("token-form").hidden = false;
      throw new Error("the server wants a bearer token");
    }
    return response;
  }

  async function failure(response) {
    try {
      const body = await response.json();
      return new Error(`${response.status}: ${body.error.message || body.error}`);
    } catch (_) {
      return new Error(`${response.status} ${response.statusText}`);
    }
  }

  function setStatus(text, kind) {
    const status = $("status");
    status.textContent = text;
    status.className = "status " + kind;
  }

  async function tick() {
    const started = performance.now();
    try {
      const response = await api("v1/viewer/streams");
      if (!response.ok) throw await failure(response);
      const data = await response.json();
      if (model === null) setModel(data);
      if (!selected || !data.streams.some((s) => s.stream_id === selected)) {
        selected = data.streams.length ? data.streams[0].stream_id : null;
      }
      renderTable(data);
      const row = data.streams.find((s) => s.stream_id === selected);
      if (!row) clearDetail();
      else if (!row.last_frame) clearDetail(`${selected}: no frame yet`);
      else if (!shown || shown.stream !== selected || shown.last.key !== row.last_frame.key) await refreshDetail();
      updates += 1;
      document.body.dataset.updates = String(updates);
      document.body.dataset.lastUpdate = String(Date.now());
      setStatus(`live · ${new Date().toLocaleTimeString()}`, "ok");
    } catch (error) {
      setStatus(String(error.message || error), "error");
    }
    setTimeout(tick, Math.max(0, POLL_MS - (performance.now() - started)));
  }

  function setModel(data) {
    model = data.model;
    $("model").textContent = `${model.name} · ${model.runtime} · ${model.image_width}×${model.image_height}`;
    if (threshold === null) threshold = data.score_threshold;
    $("threshold").value = String(threshold);
    $("threshold-value").textContent = threshold.toFixed(2);
    const legend = $("legend");
    legend.replaceChildren();
    for (const label of model.detection_classes) {
      const item = document.createElement("li");
      item.textContent = label.replaceAll("_", " ");
      item.style.setProperty("--swatch", colour(CLASS_COLOURS, label));
      legend.append(item);
    }
    for (const label of model.map_classes) {
      const item = document.createElement("li");
      item.textContent = "map: " + label.replaceAll("_", " ");
      item.style.setProperty("--swatch", colour(MAP_COLOURS, label));
      legend.append(item);
    }
  }

  async function refreshDetail() {
    const stream = selected;
    const headers = shown && shown.stream === stream && shown.etag ? { "If-None-Match": shown.etag } : {};
    const response = await api(`v1/streams/${encodeURIComponent(stream)}/last`, headers);
    if (response.status === 304) return;
    if (response.status === 404) {
      clearDetail(`${stream}: no frame yet`);
      return;
    }
    if (!response.ok) throw await failure(response);
    const last = await response.json();
    const images = {};
    for (const camera of last.images) {
      const url = `v1/streams/${encodeURIComponent(stream)}/last/${encodeURIComponent(camera)}?key=${last.key}`;
      const got = await api(url);
      if (got.status === 404) return; // a newer frame replaced this one: the next poll shows it
      if (!got.ok) throw await failure(got);
      images[camera] = await createImageBitmap(await got.blob());
    }
    if (selected !== stream) return;
    shown = { stream, etag: response.headers.get("ETag"), last, images };
    drawDetail();
  }

  // --- the streams table ------------------------------------------------------------------

  function renderTable(data) {
    const body = $("streams").tBodies[0];
    const rows = [];
    const streams = [...data.streams].sort((a, b) => a.stream_id.localeCompare(b.stream_id));
    for (const s of streams) {
      const row = document.createElement("tr");
      row.dataset.streamId = s.stream_id;
      if (s.stream_id === selected) row.className = "selected";
      const reset = s.last_reset;
      const latency = s.latency_ms;
      const cells = [
        s.stream_id,
        String(s.frames),
        s.frames_per_s.toFixed(1),
        reset ? `${reset.reason} @${reset.frame_index}, ${ago(reset.age_s)}` : "–",
        latency ? `${latency.last.toFixed(1)} / ${latency.mean.toFixed(1)}` : "–",
        s.idle_s.toFixed(1),
      ];
      cells.forEach((text, i) => {
        const cell = document.createElement("td");
        cell.textContent = text;
        if (i === 3 && reset) cell.className = reset.reason === "new" ? "reset-new" : "reset-alert";
        row.append(cell);
      });
      row.addEventListener("click", () => {
        selected = s.stream_id;
        shown = null;
        for (const r of body.rows) r.classList.toggle("selected", r.dataset.streamId === selected);
        refreshDetail().catch((error) => setStatus(String(error.message || error), "error"));
      });
      rows.push(row);
    }
    body.replaceChildren(...rows);
    $("streams").dataset.count = String(streams.length);
    $("stream-count").textContent = `${streams.length} of at most ${data.max_streams}`;
    $("no-streams").hidden = streams.length > 0;
  }

  function ago(seconds) {
    if (seconds < 60) return `${seconds.toFixed(0)} s ago`;
    if (seconds < 3600) return `${(seconds / 60).toFixed(0)} min ago`;
    return `${(seconds / 3600).toFixed(1)} h ago`;
  }

  // --- the chosen stream's last frame -----------------------------------------------------

  function clearDetail(message) {
    shown = null;
    $("detail").dataset.streamId = selected || "";
    $("detail").dataset.frameIndex = "";
    $("detail-title").textContent = message || "No stream chosen";
    $("detail-meta").textContent = "";
    $("cameras").replaceChildren();
    $("cameras").dataset.boxes = "0";
    cameraCanvases = {};
    const bev = $("bev");
    bev.getContext("2d").clearRect(0, 0, bev.width, bev.height);
    bev.dataset.boxes = "0";
    $("timing").replaceChildren();
    $("timing-text").textContent = "";
    $("plan-text").textContent = "";
  }

  function kept() {
    const answer = shown.last.answer;
    if (!answer) return { detections: [], map: [] };
    return {
      detections: answer.detections.filter((d) => d.score >= threshold),
      map: answer.map.filter((m) => m.score >= threshold),
    };
  }

  function drawDetail() {
    if (!shown) return;
    const { last } = shown;
    const answer = last.answer;
    const detail = $("detail");
    detail.dataset.streamId = last.stream_id;
    detail.dataset.frameIndex = String(last.frame_index);
    $("detail-title").textContent = `${last.stream_id} · frame ${last.frame_index}`;
    const memory = answer ? `memory ${answer.memory.frames} frames` : "";
    const reset = last.reset_reason ? ` · reset: ${last.reset_reason}` : "";
    const note = answer ? "" : " · its answer is not kept (the frame came as tensors, over KServe v2)";
    $("detail-meta").textContent = `timestamp ${last.timestamp.toFixed(3)} s · ${memory}${reset}${note}`;
    const { detections, map } = kept();
    drawCameras(detections);
    drawBev(detections, map, answer ? answer.plan : null, last.ego_path);
    drawTiming(answer);
  }

  function drawCameras(detections) {
    const container = $("cameras");
    const cameras = CAMERA_LAYOUT.filter((c) => c in shown.last.rig).concat(
      Object.keys(shown.last.rig).filter((c) => !CAMERA_LAYOUT.includes(c)),
    );
    if (Object.keys(cameraCanvases).join() !== cameras.join()) {
      container.replaceChildren();
      cameraCanvases = {};
      for (const camera of cameras) {
        const figure = document.createElement("figure");
        const canvas = document.createElement("canvas");
        canvas.dataset.camera = camera;
        const caption = document.createElement("figcaption");
        caption.textContent = camera.replace("CAM_", "").replaceAll("_", " ").toLowerCase();
        figure.append(canvas, caption);
        container.append(figure);
        cameraCanvases[camera] = canvas;
      }
    }
    let total = 0;
    for (const camera of cameras) {
      const canvas = cameraCanvases[camera];
      const image = shown.images[camera];
      canvas.width = image ? image.width : model.image_width;
      canvas.height = image ? image.height : model.image_height;
      const g = canvas.getContext("2d");
      g.fillStyle = "#000";
      g.fillRect(0, 0, canvas.width, canvas.height);
      if (image) g.drawImage(image, 0, 0);
      const count = drawBoxesInCamera(g, canvas, shown.last.rig[camera], detections);
      canvas.dataset.boxes = String(count);
      total += count;
    }
    container.dataset.boxes = String(total);
  }

  function egoToCamera(camToEgo) {
    // the inverse of a rigid transform: R^T, -R^T t
    const r = [0, 1, 2].map((i) => [0, 1, 2].map((j) => camToEgo[j][i]));
    const t = [0, 1, 2].map((i) => -(r[i][0] * camToEgo[0][3] + r[i][1] * camToEgo[1][3] + r[i][2] * camToEgo[2][3]));
    return (p) => [0, 1, 2].map((i) => r[i][0] * p[0] + r[i][1] * p[1] + r[i][2] * p[2] + t[i]);
  }

  function boxCorners(d) {
    // core/rig.py's box_corners: index 4 * ix + 2 * iy + iz, signs (1, -1) each; length along the box's x
    const [w, l, h] = d.size;
    const c = Math.cos(d.yaw);
    const s = Math.sin(d.yaw);
    const corners = [];
    for (const sx of [1, -1]) {
      for (const sy of [1, -1]) {
        for (const sz of [1, -1]) {
          const x = (sx * l) / 2;
          const y = (sy * w) / 2;
          corners.push([c * x - s * y + d.center[0], s * x + c * y + d.center[1], (sz * h) / 2 + d.center[2]]);
        }
      }
    }
    return corners;
  }

  const EDGES = [];
  for (let i = 0; i < 8; i++) for (const bit of [1, 2, 4]) if (!(i & bit)) EDGES.push([i, i | bit]);
  const FRONT_CROSS = [[0, 3], [1, 2]]; // the front face's diagonals mark the heading

  function drawBoxesInCamera(g, canvas, calibration, detections) {
    const toCamera = egoToCamera(calibration.cam_to_ego);
    const k = calibration.intrinsics;
    const project = (p) => [(k[0][0] * p[0] + k[0][1] * p[1]) / p[2] + k[0][2], (k[1][1] * p[1]) / p[2] + k[1][2]];
    const inside = (uv) => uv[0] >= 0 && uv[0] <= canvas.width && uv[1] >= 0 && uv[1] <= canvas.height;
    const scale = canvas.width / (canvas.clientWidth || canvas.width); // canvas pixels per CSS pixel
    let count = 0;
    for (const d of detections) {
      const points = boxCorners(d).map(toCamera);
      const segments = [];
      for (const [a, b] of EDGES.concat(FRONT_CROSS)) {
        let p = points[a];
        let q = points[b];
        if (p[2] < NEAR_M && q[2] < NEAR_M) continue;
        if (p[2] < NEAR_M || q[2] < NEAR_M) {
          const t = (NEAR_M - p[2]) / (q[2] - p[2]);
          const cut = [0, 1, 2].map((i) => p[i] + t * (q[i] - p[i]));
          if (p[2] < NEAR_M) p = cut;
          else q = cut;
        }
        segments.push([project(p), project(q)]);
      }
      if (!segments.some(([u, v]) => inside(u) || inside(v))) continue;
      count += 1;
      const c = colour(CLASS_COLOURS, d.label);
      g.strokeStyle = c;
      g.lineWidth = 1.5 * scale;
      g.beginPath();
      for (const [u, v] of segments) {
        g.moveTo(u[0], u[1]);
        g.lineTo(v[0], v[1]);
      }
      g.stroke();
      const top = segments.flat().filter(inside).reduce((best, uv) => (uv[1] < best[1] ? uv : best), [0, Infinity]);
      if (Number.isFinite(top[1])) {
        g.font = `${(10 * scale).toFixed(1)}px system-ui, sans-serif`;
        g.fillStyle = c;
        g.fillText(`${d.label} ${d.score.toFixed(2)}`, top[0], Math.max(10 * scale, top[1] - 2 * scale));
      }
    }
    return count;
  }

  function drawBev(detections, map, plan, egoPath) {
    const canvas = $("bev");
    const g = canvas.getContext("2d");
    const size = canvas.width;
    const range = parseFloat($("range").value);
    const scale = size / (2 * range);
    const cx = size / 2;
    const cy = size / 2;
    const at = (x, y) => [cx - y * scale, cy - x * scale]; // x forward is up, y left is left
    const line = (points, close) => {
      g.beginPath();
      points.forEach(([x, y], i) => {
        const [u, v] = at(x, y);
        if (i === 0) g.moveTo(u, v);
        else g.lineTo(u, v);
      });
      if (close) g.closePath();
    };
    g.fillStyle = "#0b0e11";
    g.fillRect(0, 0, size, size);
    // rings every 10 m
    g.strokeStyle = "#1f262e";
    g.lineWidth = 1;
    g.fillStyle = "#4a5562";
    g.font = "10px system-ui, sans-serif";
    for (let r = 10; r <= range * 1.5; r += 10) {
      g.beginPath();
      g.arc(cx, cy, r * scale, 0, 2 * Math.PI);
      g.stroke();
      g.fillText(`${r} m`, cx + 3, cy - r * scale - 2);
    }
    // map elements
    g.lineWidth = 2;
    for (const element of map) {
      g.strokeStyle = colour(MAP_COLOURS, element.label);
      g.globalAlpha = 0.5 + 0.5 * element.score;
      line(element.points, false);
      g.stroke();
    }
    g.globalAlpha = 1;
    // the ego's recent path
    if (egoPath && egoPath.length > 1) {
      g.strokeStyle = "#c0c6ce";
      g.setLineDash([4, 4]);
      g.lineWidth = 2;
      line(egoPath, false);
      g.stroke();
      g.setLineDash([]);
    }
    // forecasts, each mode as dark as it is probable
    g.lineWidth = 1.5;
    for (const d of detections) {
      g.strokeStyle = colour(CLASS_COLOURS, d.label);
      for (const mode of d.forecast) {
        g.globalAlpha = Math.max(0.06, mode.probability);
        line([d.center, ...mode.trajectory], false);
        g.stroke();
      }
    }
    g.globalAlpha = 1;
    // boxes: footprint, heading, score
    for (const d of detections) {
      const [w, l] = d.size;
      const c = Math.cos(d.yaw);
      const s = Math.sin(d.yaw);
      const corner = (sx, sy) => [d.center[0] + c * sx * (l / 2) - s * sy * (w / 2), d.center[1] + s * sx * (l / 2) + c * sy * (w / 2)];
      const colourOf = colour(CLASS_COLOURS, d.label);
      g.strokeStyle = colourOf;
      g.fillStyle = colourOf;
      g.lineWidth = 1.5;
      line([corner(1, 1), corner(1, -1), corner(-1, -1), corner(-1, 1)], true);
      g.globalAlpha = 0.25;
      g.fill();
      g.globalAlpha = 1;
      g.stroke();
      line([d.center, [d.center[0] + c * (l / 2), d.center[1] + s * (l / 2)]], false);
      g.stroke();
      const [u, v] = at(d.center[0], d.center[1]);
      g.font = "9px system-ui, sans-serif";
      g.fillText(d.score.toFixed(2), u + 4, v - 4);
    }
    // the plan under its command
    if (plan && plan.trajectory.length) {
      g.strokeStyle = "#7CFC00";
      g.fillStyle = "#7CFC00";
      g.lineWidth = 3;
      line([[0, 0], ...plan.trajectory], false);
      g.stroke();
      for (const [x, y] of plan.trajectory) {
        const [u, v] = at(x, y);
        g.beginPath();
        g.arc(u, v, 2.5, 0, 2 * Math.PI);
        g.fill();
      }
      const [x, y] = plan.trajectory[plan.trajectory.length - 1];
      const [u, v] = at(x, y);
      g.font = "12px system-ui, sans-serif";
      g.fillText(`plan: ${plan.command}`, u + 6, v);
    }
    // the ego
    const [w, l] = EGO_WL;
    g.fillStyle = "#ffffff";
    const [u0, v0] = at(l / 2, w / 2);
    g.fillRect(u0, v0, w * scale, l * scale);
    canvas.dataset.boxes = String(detections.length);
    canvas.dataset.threshold = String(threshold);
  }

  function drawTiming(answer) {
    const bar = $("timing");
    bar.replaceChildren();
    if (!answer) {
      $("timing-text").textContent = "no answer kept";
      $("plan-text").textContent = "";
      return;
    }
    const timing = answer.timing_ms;
    for (const stage of STAGES) {
      const part = document.createElement("div");
      part.className = stage;
      part.title = `${stage} ${timing[stage].toFixed(2)} ms`;
      part.style.flexGrow = String(Math.max(timing[stage], 0.001));
      bar.append(part);
    }
    const parts = STAGES.map((stage) => `${stage} ${timing[stage].toFixed(1)}`).join(" · ");
    $("timing-text").textContent = `${parts} · total ${timing.total.toFixed(1)} ms · batch of ${answer.batch_size}`;
    const plan = answer.plan;
    const end = plan.trajectory.length ? plan.trajectory[plan.trajectory.length - 1] : [0, 0];
    $("plan-text").textContent =
      `command: ${plan.command} · ${plan.trajectory.length} waypoints every ${plan.step_s} s · ` +
      `ends ${end[0].toFixed(1)} m ahead, ${end[1].toFixed(1)} m ${end[1] >= 0 ? "left" : "right"}`;
  }

  // --- controls ---------------------------------------------------------------------------

  $("threshold").addEventListener("input", (event) => {
    threshold = parseFloat(event.target.value);
    $("threshold-value").textContent = threshold.toFixed(2);
    drawDetail();
  });
  $("range").addEventListener("change", drawDetail);
  $("token-form").addEventListener("submit", (event) => {
    event.preventDefault();
    token = $("token-input").value.trim();
    sessionStorage.setItem("drivemamba.token", token);
    $("token-form").hidden = true;
  });

  tick();
})();
