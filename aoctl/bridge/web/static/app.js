// The live view's glue: each server-sent snapshot redrawn with Plotly (served by the daemon's host).
"use strict";
const $ = (id) => document.getElementById(id);
const margin = { l: 50, r: 20, t: 35, b: 40 };
const config = { displaylogo: false, responsive: true, displayModeBar: false };
let runningJob = null;

function fmt(x, digits) { return x === null || x === undefined ? "-" : Number(x).toFixed(digits); }
// One Strehl for one state: the calibration's estimate with its uncertainty (one standard deviation),
// as the CLI and the report print it (aoctl.control.calibration_result.format_strehl).
function strehlText(x, u) {
  if (x === null || x === undefined) return "not recorded";
  if (u === null || u === undefined) return `${fmt(x, 3)} (uncertainty unknown)`;
  const digits = u >= 0.001 || u === 0 ? 3 : Math.min(6, -Math.floor(Math.log10(u)));
  return `${fmt(x, digits)} ± ${fmt(u, digits)}`;
}
function localTime(t) { return new Date(t * 1000).toLocaleTimeString(); }

function draw(id, traces, layout) {
  Plotly.react(id, traces, Object.assign({ margin: margin }, layout), config);
}

function mapPlot(id, title, m) {
  if (!m) return;
  const lim = Math.max(1e-6, ...m.map.flat().filter((v) => v !== null).map(Math.abs));
  const n = m.map.length, axis = Array.from({ length: n }, (_, i) => (2 * i + 1 - n) / n);
  draw(id, [{ z: m.map, x: axis, y: axis, type: "heatmap", colorscale: "RdBu",
               zmin: -lim, zmax: lim, colorbar: { title: { text: "waves" } } }],
       { title: { text: `${title}: RMS ${fmt(m.rms, 4)}, PV ${fmt(m.pv, 3)} waves`, font: { size: 13 } },
         xaxis: { title: { text: "x (pupil radii)" }, scaleanchor: "y" }, yaxis: { title: { text: "y (pupil radii)" } } });
}

function focalStrehl(s, f) {
  const st = s.status.strehl;  // the same number as the header's when this is the run's final measurement
  if (st && f.acquisition === "final" && st.run_dir.split("/").pop() === f.run) {
    return `Strehl ${strehlText(st.estimate, st.uncertainty)}`;
  }
  return `Strehl ${strehlText(f.strehl, f.strehl_uncertainty)}`;
}

function header(s) {
  const st = s.status, loop = st.loop;
  $("connection").textContent = "connected"; $("connection").className = "state ok";
  $("loop-state").textContent = loop.driven_by ? `closed by the ${loop.driven_by} job` : loop.running ? "running" : "stopped";
  $("loop-state").className = "state " + (loop.running ? "ok" : "muted");
  $("loop-figures").textContent = loop.running
    ? `${fmt(loop.rate_hz, 0)} Hz, residual ${fmt(loop.residual_rms_px, 3)} px (${fmt(loop.residual_rms_waves, 4)} waves), gain ${loop.gain}`
    : "";
  $("strehl").textContent = st.strehl ? `${strehlText(st.strehl.estimate, st.strehl.uncertainty)} (${Math.round(st.strehl.age_s)} s ago)` : "-";
  $("mirror-state").textContent = `${st.mirror.state}, max |V| ${fmt(st.mirror.max_abs_v, 0)}`;
  $("holder").textContent = st.control.holder ? (st.control.holder === you ? "this page" : st.control.holder) : "nobody";
  $("fault").textContent = st.fault ? "fault: " + st.fault : "";
  const job = st.job;
  runningJob = job ? job.job : null;
  $("job").textContent = job ? `${job.kind} ${job.job}` : "none";
  $("job-progress").value = job ? job.progress : 0;
  $("job-text").textContent = job ? `${Math.round(100 * job.progress)} %` : "";
  $("cancel").disabled = !job;
}

function plots(s) {
  const r = s.residual;
  draw("residual-plot", [
    { x: r.map((p) => new Date(p[0] * 1000)), y: r.map((p) => p[1]), name: "slope error (px)", mode: "lines" },
    { x: r.map((p) => new Date(p[0] * 1000)), y: r.map((p) => p[2]), name: "its Noll fit (waves)", mode: "lines", yaxis: "y2" },
  ], { title: { text: "loop residual", font: { size: 13 } }, yaxis: { title: { text: "px RMS" }, rangemode: "tozero" },
       yaxis2: { title: { text: "waves RMS" }, overlaying: "y", side: "right", rangemode: "tozero" },
       legend: { orientation: "h", y: -0.25 } });
  const h = s.strehl_history;
  draw("strehl-plot", [
    { x: h.iteration, y: h.estimated, name: "estimated, ± 1 σ", mode: "lines+markers",
      error_y: { type: "data", array: h.uncertainty.map((u) => u ?? 0), visible: true } },
    { x: h.iteration, y: h.true, name: "true (simulator)", mode: "lines+markers" },
  ], { title: { text: `Strehl per calibration iteration${h.job ? " (job " + h.job + ")" : ""}`, font: { size: 13 } },
       xaxis: { title: { text: "iteration" }, dtick: 1 }, yaxis: { title: { text: "Strehl ratio" } } });
  const f = s.focal;
  if (f) {
    const n = f.log_image.length, axis = Array.from({ length: n }, (_, i) => (i - n / 2) * 2 * f.half_width_lambda_d / n);
    draw("focal-plot", [{ z: f.log_image, x: axis, y: axis, type: "heatmap", colorscale: "Inferno", zmin: -f.decades, zmax: 0,
                          colorbar: { title: { text: "log10 (peak)" } } }],
         { title: { text: `focal spot, ${f.acquisition} of run ${f.run}: ${focalStrehl(s, f)}`, font: { size: 13 } },
           xaxis: { title: { text: "x (λF/D)" }, scaleanchor: "y" }, yaxis: { title: { text: "y (λF/D)" } } });
  }
  if (s.spots) {
    const on = s.spots.valid;
    const pick = (a, want) => a.filter((_, i) => on[i] === want);
    draw("spots-plot", [
      { x: pick(s.spots.col, true), y: pick(s.spots.row, true), mode: "markers", name: "valid", marker: { size: 3, color: "#0a6b2d" } },
      { x: pick(s.spots.col, false), y: pick(s.spots.row, false), mode: "markers", name: "not valid", marker: { size: 4, color: "#b00020", symbol: "x" } },
    ], { title: { text: `Shack-Hartmann spots: ${on.filter((v) => v).length} of ${on.length} valid`, font: { size: 13 } },
         xaxis: { title: { text: "column (px)" }, scaleanchor: "y" }, yaxis: { title: { text: "row (px)" } } });
  }
  mapPlot("wavefront-plot", "measured wavefront", s.wavefront);
  mapPlot("reference-plot", "WFS reference", s.reference);
  const m = s.mirror, lay = s.layout, lim = s.limits;
  const volts = m.applied_v || [];
  draw("mirror-plot", [
    { x: lay.outline_x, y: lay.outline_y, mode: "lines", line: { color: "#bbb", width: 1 }, hoverinfo: "skip", showlegend: false },
    { x: lay.x, y: lay.y, mode: "markers", text: volts.map((v, i) => `electrode ${i}: ${fmt(v, 1)} V`), hoverinfo: "text",
      marker: { size: lay.x.map((_, i) => (i >= lay.x.length - lay.solid ? 22 : 14)), color: volts, cmin: lim.min_v, cmax: lim.max_v,
                colorscale: "RdBu", line: { color: "#333", width: 1 },
                colorbar: { title: { text: "V" } } }, showlegend: false },
  ], { title: { text: `mirror voltages (limits ${lim.min_v} to ${lim.max_v} V)${m.state === "unknown" ? ": state unknown" : ""}`, font: { size: 13 } },
       xaxis: { title: { text: "x (mm)" }, scaleanchor: "y" }, yaxis: { title: { text: "y (mm)" } } });
  $("events").innerHTML = "";
  for (const e of s.events) {
    const div = document.createElement("div");
    div.className = e.level === "info" ? "" : "bad";
    div.textContent = `${localTime(e.time)} ${e.kind}: ${e.message}`;
    $("events").appendChild(div);
  }
}

function update(s) {
  $("seq").textContent = s.seq;
  if (!s.connected) {
    $("connection").textContent = "unreachable: " + (s.error || "");
    $("connection").className = "state bad";
    return;
  }
  if (you === null && s.seq % 5 === 1) whoami();  // the daemon was not there when the page loaded
  header(s);
  plots(s);
}

// Commands go as this page's session (its token is in the page); what moves the mirror is confirmed first.
const token = document.querySelector('meta[name="aoctl-token"]').content;
let you = null;

async function post(path, doc) {
  const reply = await fetch(path, { method: "POST", credentials: "same-origin",
                                    headers: { "Content-Type": "application/json", "X-Aoctl-Token": token },
                                    body: JSON.stringify(doc) });
  return reply.json();
}

async function whoami() {
  const doc = await post("/api/whoami", {});
  if (doc.ok) { you = doc.control.you; $("you").textContent = `this page is ${you}`; }
}

async function send(doc, moves, what) {
  if (moves && !window.confirm(`${what}: this moves the mirror. Go on?`)) return null;
  const reply = await post("/api/command", moves ? Object.assign({ confirmed: true }, doc) : doc);
  $("command-result").textContent = reply.ok ? `${what}: sent` : `${what}: refused: ${reply.message}`;
  $("command-result").className = reply.ok ? "ok" : "bad";
  return reply;
}

$("cancel").addEventListener("click", async () => {
  if (!runningJob) return;
  const doc = await send({ cmd: "job.cancel", job: runningJob }, false, "cancel");
  $("cancel-result").textContent = doc.ok ? "cancel sent" : "refused: " + doc.message;
});
$("take").addEventListener("click", () => send({ cmd: "control.take" }, false, "take control"));
$("release").addEventListener("click", () => send({ cmd: "control.release" }, false, "release control"));
$("measure").addEventListener("click", () => send({ cmd: "interaction.measure" }, true, "measure the interaction matrix"));
$("calibrate").addEventListener("click", () => {
  const n = Number($("iterations").value);
  send({ cmd: "calibrate", iterations: n }, true, `calibrate, ${n} iterations`);
});
$("loop-close").addEventListener("click", () => send({ cmd: "loop.start" }, true, "close the loop"));
$("loop-open").addEventListener("click", () => send({ cmd: "loop.stop" }, true, "open the loop"));
$("set-gain").addEventListener("click", () => {
  const g = Number($("gain").value);
  send({ cmd: "loop.gain", gain: g }, true, `gain ${g}`);
});
$("safe").addEventListener("click", () => send({ cmd: "mirror.safe" }, false, "mirror to safe"));
whoami();

const source = new EventSource("/api/stream");
source.onmessage = (event) => update(JSON.parse(event.data));
source.onerror = () => { $("connection").textContent = "no stream from the view's server"; $("connection").className = "state bad"; };
