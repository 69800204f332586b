// Canvas drawing: colour maps, images with a colourbar and a scale bar, line plots.

// matplotlib's gray and magma (magma sampled at 9 points, linearly interpolated between them)
const MAPS = {
  gray: [[0, 0, 0], [255, 255, 255]],
  magma: [[0, 0, 4], [28, 16, 68], [79, 18, 123], [129, 37, 129], [181, 54, 122],
          [229, 80, 100], [251, 135, 97], [254, 194, 135], [252, 253, 191]],
};

export function lut(name) {
  const stops = MAPS[name], out = new Uint8ClampedArray(256 * 3);
  for (let i = 0; i < 256; i++) {
    const x = (i / 255) * (stops.length - 1), k = Math.min(Math.floor(x), stops.length - 2), f = x - k;
    for (let c = 0; c < 3; c++) out[3 * i + c] = stops[k][c] + f * (stops[k + 1][c] - stops[k][c]);
  }
  return out;
}

const LUTS = {};
const lutOf = (name) => (LUTS[name] ||= lut(name));

// Draw a rows x cols image scaled to the canvas, values vmin..vmax through the colour map.
export function drawImage(canvas, frame, mapName) {
  const { rows, cols, pixels, vmin, vmax } = frame;
  const L = lutOf(mapName), span = vmax > vmin ? vmax - vmin : 1;
  const img = new ImageData(cols, rows), d = img.data;
  for (let i = 0; i < rows * cols; i++) {
    const v = pixels[i];
    const k = Number.isFinite(v) ? Math.max(0, Math.min(255, Math.round(((v - vmin) / span) * 255))) : 0;
    d[4 * i] = L[3 * k]; d[4 * i + 1] = L[3 * k + 1]; d[4 * i + 2] = L[3 * k + 2]; d[4 * i + 3] = 255;
  }
  const off = drawImage.off ||= new OffscreenCanvas(cols, rows);
  if (off.width !== cols || off.height !== rows) { off.width = cols; off.height = rows; }
  off.getContext("2d").putImageData(img, 0, 0);
  const ctx = canvas.getContext("2d");
  ctx.imageSmoothingEnabled = false;
  ctx.drawImage(off, 0, 0, canvas.width, canvas.height);
}

export function niceTicks(lo, hi, n = 5) {
  if (!(hi > lo)) return [lo];
  const raw = (hi - lo) / n, mag = 10 ** Math.floor(Math.log10(raw));
  const step = [1, 2, 5, 10].map((m) => m * mag).find((s) => s >= raw);
  const out = [];
  for (let t = Math.ceil(lo / step) * step; t <= hi + step * 1e-9; t += step) out.push(+t.toPrecision(12));
  return out;
}

const fmt = (v) => (Math.abs(v) >= 1e4 || (Math.abs(v) < 1e-2 && v !== 0) ? v.toExponential(1) : +v.toPrecision(3));

export function drawColourbar(canvas, vmin, vmax, mapName, unit) {
  const ctx = canvas.getContext("2d"), L = lutOf(mapName), w = 16, top = 8, h = canvas.height - 16;
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  for (let y = 0; y < h; y++) {
    const k = Math.round(255 * (1 - y / (h - 1)));
    ctx.fillStyle = `rgb(${L[3 * k]},${L[3 * k + 1]},${L[3 * k + 2]})`;
    ctx.fillRect(2, top + y, w, 1);
  }
  ctx.strokeStyle = "#333"; ctx.strokeRect(2.5, top + 0.5, w, h - 1);
  ctx.fillStyle = "#222"; ctx.font = "11px system-ui";
  for (const t of niceTicks(vmin, vmax, 5)) {
    const y = top + (1 - (t - vmin) / (vmax - vmin || 1)) * (h - 1);
    ctx.fillRect(w + 2, y, 4, 1);
    ctx.fillText(fmt(t), w + 8, y + 4);
  }
  if (unit) { ctx.save(); ctx.translate(canvas.width - 3, top + h / 2); ctx.rotate(-Math.PI / 2);
    ctx.textAlign = "center"; ctx.fillText(unit, 0, 0); ctx.restore(); }
}

// A scale bar under an image of `cols` pixels drawn `canvas.width` wide: mm when mmPerPx is known.
export function drawScaleBar(canvas, cols, mmPerPx, note) {
  const ctx = canvas.getContext("2d"), scale = canvas.width / cols;
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  ctx.fillStyle = "#111"; ctx.font = "12px system-ui";
  let lenPx, label;
  if (mmPerPx) {
    // the largest 1, 2 or 5 x 10^k mm that fits in a quarter of the image width
    const want = (cols * mmPerPx) / 4, mag = 10 ** Math.floor(Math.log10(want));
    const mm = [5, 2, 1].map((f) => f * mag).find((x) => x <= want);
    lenPx = mm / mmPerPx; label = `${+mm.toPrecision(3)} mm`;
  } else {
    lenPx = 10 ** Math.floor(Math.log10(cols / 3)); label = `${lenPx} px`;
  }
  ctx.fillRect(6, 6, lenPx * scale, 6);
  ctx.fillText(label + (note ? `  (${note})` : ""), 6, 28);
}

// Line plot: series [{x: [], y: [], colour, dash, label, dots}], axis labels; returns the mapping.
export function drawLines(canvas, series, { xlabel = "", ylabel = "", xlim = null, marks = [] } = {}) {
  const ctx = canvas.getContext("2d"), W = canvas.width, H = canvas.height;
  const m = { l: 64, r: 12, t: 10, b: 36 };
  ctx.clearRect(0, 0, W, H);
  let xs = [], ys = [];
  for (const s of series) { xs = xs.concat(s.x); ys = ys.concat(s.y.filter(Number.isFinite)); }
  for (const mk of marks) if (mk.y !== undefined) ys.push(mk.y);
  if (xlim) xs = xs.concat(xlim);
  let x0 = Math.min(...xs), x1 = Math.max(...xs), y0 = Math.min(...ys), y1 = Math.max(...ys);
  if (!xs.length) { x0 = 0; x1 = 1; } if (!ys.length) { y0 = 0; y1 = 1; }
  if (x1 === x0) x1 = x0 + 1; if (y1 === y0) { y0 -= 1; y1 += 1; }
  const pad = 0.05 * (y1 - y0); y0 -= pad; y1 += pad;
  const X = (v) => m.l + ((v - x0) / (x1 - x0)) * (W - m.l - m.r);
  const Y = (v) => H - m.b - ((v - y0) / (y1 - y0)) * (H - m.t - m.b);
  ctx.strokeStyle = "#999"; ctx.fillStyle = "#222"; ctx.font = "11px system-ui"; ctx.lineWidth = 1;
  ctx.strokeRect(m.l + 0.5, m.t + 0.5, W - m.l - m.r, H - m.t - m.b);
  for (const t of niceTicks(x0, x1, 6)) { ctx.fillRect(X(t), H - m.b, 1, 4); ctx.fillText(fmt(t), X(t) - 10, H - m.b + 15); }
  ctx.textAlign = "right";
  for (const t of niceTicks(y0, y1, 5)) { ctx.fillRect(m.l - 4, Y(t), 4, 1); ctx.fillText(fmt(t), m.l - 6, Y(t) + 4); }
  ctx.textAlign = "left";
  ctx.fillText(xlabel, W / 2 - 30, H - 4);
  ctx.save(); ctx.translate(12, H / 2 + 40); ctx.rotate(-Math.PI / 2); ctx.fillText(ylabel, 0, 0); ctx.restore();
  for (const mk of marks) {
    ctx.strokeStyle = mk.colour; ctx.setLineDash(mk.dash || [4, 3]); ctx.beginPath();
    if (mk.y !== undefined) { ctx.moveTo(m.l, Y(mk.y)); ctx.lineTo(W - m.r, Y(mk.y)); }
    else { ctx.moveTo(X(mk.x), m.t); ctx.lineTo(X(mk.x), H - m.b); }
    ctx.stroke(); ctx.setLineDash([]);
  }
  let ly = m.t + 14;
  // the legend at the top right, as wide as its longest label
  const lw = Math.max(0, ...series.filter((s) => s.label).map((s) => ctx.measureText(s.label).width));
  const lx = W - m.r - lw - 24;
  for (const s of series) {
    ctx.strokeStyle = s.colour; ctx.fillStyle = s.colour; ctx.lineWidth = s.width || 1.5;
    ctx.setLineDash(s.dash || []);
    ctx.beginPath();
    let on = false;
    for (let i = 0; i < s.x.length; i++) {
      if (!Number.isFinite(s.y[i])) { on = false; continue; }
      on ? ctx.lineTo(X(s.x[i]), Y(s.y[i])) : ctx.moveTo(X(s.x[i]), Y(s.y[i])); on = true;
    }
    ctx.stroke(); ctx.setLineDash([]);
    if (s.dots) for (let i = 0; i < s.x.length; i++) ctx.fillRect(X(s.x[i]) - 1.5, Y(s.y[i]) - 1.5, 3, 3);
    if (s.label) { ctx.fillRect(lx, ly - 4, 14, 2); ctx.fillText(s.label, lx + 18, ly); ly += 14; }
  }
  for (const mk of marks) if (mk.label) { ctx.fillStyle = mk.colour; ctx.fillText(mk.label, m.l + 6, ly); ly += 14; }
  return { X, Y };
}
