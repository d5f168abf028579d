// cqi studio: the page. It draws what the studio's API returns and sends the person's edits to
// it; every edit, explanation and evaluation is made by the Python package (no tree logic here).
"use strict";

const SVGNS = "http://www.w3.org/2000/svg";
const LEVEL = 74; // vertical distance between depths (SVG units)
const LEAF_H = 32, BRANCH_H = 38;
const PAD = 16;
const GAP = 8; // at least this much between two boxes at the same depth
const SANS = getComputedStyle(document.documentElement).fontFamily;
const MONO = 'ui-monospace, "DejaVu Sans Mono", Menlo, Consolas, monospace';

const $ = (id) => document.getElementById(id);

let S = null; // the state from /api/state
let selected = null; // selected node id
let explanation = null; // the last explanation shown
let startSeed = 0; // next seed of "Start state"
let evaluation = null; // {result, revision}
let pictures = null; // {episodes, maps, revision}
let view = null; // the SVG viewBox: {x, y, w, h}
let content = null; // the drawing's bounding box: {w, h}
let busy = false;
let animate = true; // episodes: animated, or their last frames (RobotNav: the whole path)
let G = null; // the drawing's geometry: box widths and the distance between leaves (unit)
let measurer = null;
let index = new Map(); // the drawn nodes by id (a large tree is drawn from one node: a window)
let viewRoot = 0; // the node the drawing starts from

// -- talking to the studio ------------------------------------------------------------------
async function api(path, body) {
  const options = body === undefined
    ? { method: "GET" }
    : { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) };
  let response;
  try {
    response = await fetch(path, options);
  } catch (e) {
    throw new Error("the studio does not answer: is `cqi studio` still running?");
  }
  let data = null;
  try {
    data = await response.json();
  } catch (e) {
    throw new Error(`unexpected answer from the studio (HTTP ${response.status})`);
  }
  if (!response.ok) {
    const error = new Error((data && data.error) || `refused (HTTP ${response.status})`);
    error.status = response.status;
    throw error;
  }
  return data;
}

function notice(text, kind = "info") {
  const box = $("notice");
  box.textContent = "";
  const mark = el("strong", {}, kind === "error" ? "Refused: " : kind === "warning" ? "Note: " : "");
  box.append(mark, text);
  box.className = `notice ${kind}`;
  box.setAttribute("role", kind === "error" ? "alert" : "status");
  box.hidden = false;
}

function clearNotice() {
  $("notice").hidden = true;
}

// -- small DOM helpers ----------------------------------------------------------------------
function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs)) {
    if (value === undefined || value === null || value === false) continue;
    if (key === "class") node.className = value;
    else if (key === "text") node.textContent = value;
    else if (key.startsWith("on")) node.addEventListener(key.slice(2), value);
    else if (key === "dataset") Object.assign(node.dataset, value);
    else node.setAttribute(key, value === true ? "" : value);
  }
  for (const child of children.flat()) {
    if (child === null || child === undefined || child === false) continue;
    node.append(child instanceof Node ? child : String(child));
  }
  return node;
}

function svg(tag, attrs = {}, ...children) {
  const node = document.createElementNS(SVGNS, tag);
  for (const [key, value] of Object.entries(attrs)) {
    if (value === undefined || value === null) continue;
    if (key === "text") node.textContent = value;
    else if (key === "dataset") Object.assign(node.dataset, value);
    else node.setAttribute(key, value);
  }
  for (const child of children) if (child) node.append(child);
  return node;
}

function fmt(x, digits = 3) {
  if (x === null || x === undefined) return "\u2013";
  if (!Number.isFinite(x)) return x > 0 ? "\u221e" : "\u2212\u221e";
  const text = Math.abs(x) >= 1e5 || (Math.abs(x) < 1e-3 && x !== 0) ? x.toExponential(2) : x.toFixed(digits);
  return text.replace("-", "\u2212");
}

function bound(x, low) {
  if (x === null) return low ? "\u2212\u221e" : "\u221e";
  return fmt(x);
}

function pct(x, digits = 1) {
  if (x === null || x === undefined) return "\u2013";
  if (x > 0 && 100 * x < 0.5 * 10 ** -digits) return `<${(10 ** -digits).toFixed(digits)}%`;
  return `${(100 * x).toFixed(digits)}%`;
}

function swatch(colour) {
  const box = el("span", { class: "swatch", "aria-hidden": "true" });
  box.style.background = colour;
  return box;
}

function nodeOf(id) {
  return index.get(id);
}

function actionName(a) {
  return S.policy.action_names[a];
}

function colourOf(a) {
  return S.policy.colours[a];
}

// -- state ----------------------------------------------------------------------------------
async function load(root = 0) {
  try {
    setState(await api(root ? `/api/state?root=${root}` : "/api/state"));
  } catch (e) {
    notice(e.message, "error");
  }
}

async function openSubtree(root, then = null) {
  // A large tree is drawn from one node at a time: draw it from `root` (and select `then`).
  try {
    setState(await api(`/api/state?root=${root}`));
    if (then !== null && index.has(then)) select(then);
  } catch (e) {
    notice(e.message, "error");
  }
}

function setState(state, { keepSelection = false } = {}) {
  const before = S;
  S = state;
  index = new Map(S.policy.nodes.map((n) => [n.id, n]));
  const moved = before && before.policy.window.root !== S.policy.window.root;
  viewRoot = S.policy.window.root;
  if (!keepSelection || selected === null || !index.has(selected)) selected = null;
  if (!before) initForms();
  renderSummary();
  renderLegend();
  renderWindow();
  renderTree(!before || moved || before.policy.n_nodes !== S.policy.n_nodes || before.policy.depth !== S.policy.depth);
  if (!before && $("tree-box").clientWidth < 0.7 * content.w) showText(false); // a big tree: the diagram first
  renderText();
  renderNode();
  renderHistory();
  renderEffect();
}

function renderSummary() {
  const p = S.policy;
  const edits = S.history.entries.filter((e) => !e.undone).length - 1;
  const parts = [
    el("span", { class: "file" }, S.file),
    el("span", {}, S.env.available ? S.env.description : "no environment"),
    el("span", {}, `${p.n_nodes} nodes, ${p.n_leaves} leaves` + (S.modified ? ` (loaded: ${S.original.n_nodes})` : "")),
    el("span", { class: S.modified ? "badge edited" : "badge" }, S.modified ? `${edits} edit${edits === 1 ? "" : "s"}` : "as loaded"),
  ];
  $("summary").replaceChildren(...parts);
  $("undo").disabled = !S.history.can_undo;
  $("redo").disabled = !S.history.can_redo;
  $("download").setAttribute("download", S.download_name);
  $("download").title = `Save ${S.download_name}: the policy as the package's JSON, its edits listed in its metadata`;
}

function renderWindow() {
  // Above what the page can draw, say so: the drawing is a window on the tree, opened node by node.
  const w = S.policy.window;
  const box = $("window-note");
  if (w.complete) { box.hidden = true; box.replaceChildren(); return; }
  const parts = [];
  const big = S.policy.n_nodes > S.limits.max_drawn_nodes;
  parts.push(el("strong", {}, big
    ? `This tree has ${S.policy.n_nodes.toLocaleString("en")} nodes, more than the ${S.limits.max_drawn_nodes.toLocaleString("en")} this page draws. `
    : "Part of the tree: "));
  parts.push(`Shown: the first ${w.shown.toLocaleString("en")} nodes under node ${w.root} (breadth first); `
    + "\u25b8 marks a branch with more below: click \u25b8 (or its line in the text) to open it.");
  if (w.path.length > 1) {
    parts.push(el("br"), "From the root: ",
      ...w.path.flatMap((id, i) => [i ? " \u2192 " : "",
        id === w.root ? `${id}` : el("button", { type: "button", class: "link", onclick: () => openSubtree(id) }, `node ${id}`)]));
  }
  box.replaceChildren(...parts);
  box.hidden = false;
}

function renderLegend() {
  const items = S.policy.action_names.map((name, a) =>
    el("span", { class: "legend-item" }, swatch(colourOf(a)), name));
  $("legend").replaceChildren(el("span", { class: "muted" }, "leaf action:"), ...items);
}

// -- the tree -------------------------------------------------------------------------------
function textWidth(text, font) {
  measurer = measurer || document.createElement("canvas").getContext("2d");
  measurer.font = font;
  return measurer.measureText(text).width;
}

function geometry() {
  // Boxes as wide as their labels need (within limits), and leaves as close as the boxes allow.
  // In this layout two leaves at the same depth are at least 1 unit apart, a branch and a leaf
  // 1.5 units, two branches 2 units (a branch lies half a unit inside its outermost leaves).
  const nodes = S.policy.nodes;
  const leafText = Math.max(...S.policy.action_names.map((name) => textWidth(name, `650 12.5px ${SANS}`)));
  let branchText = 0;
  for (const node of nodes) {
    if (node.leaf) continue;
    branchText = Math.max(branchText, textWidth(node.feature_name, `600 12px ${SANS}`), textWidth(`< ${fmt(node.threshold)}`, `12px ${MONO}`));
  }
  const leafW = Math.min(Math.max(leafText + 16, 40), 120);
  const branchW = Math.min(Math.max(branchText + 16, 60), 168);
  const unit = Math.max(leafW + GAP, (branchW + leafW) / 3 + GAP, branchW / 2 + GAP / 2);
  return { leafW, branchW, unit };
}

function position(node) {
  return {
    x: PAD + G.branchW / 2 + node.x * G.unit,
    y: PAD + 12 + node.depth * LEVEL + BRANCH_H / 2,
  };
}

function edgeWidth(child) {
  if (child.share === null) return 1.5;
  return 1.5 + 9 * Math.sqrt(Math.max(0, Math.min(1, child.share)));
}

function pathSet() {
  return new Set(explanation ? explanation.path : []);
}

function renderTree(refit) {
  const tree = $("tree");
  const nodes = S.policy.nodes;
  const onPath = pathSet();
  const maxX = Math.max(...nodes.map((n) => n.x));
  const maxDepth = Math.max(...nodes.map((n) => n.depth));
  G = geometry();
  content = { w: 2 * PAD + G.branchW + maxX * G.unit, h: 2 * PAD + 12 + maxDepth * LEVEL + BRANCH_H + 30 };
  const edges = svg("g", { class: "edges" });
  const labels = svg("g", { class: "edge-labels" });
  const boxes = svg("g", { class: "nodes" });
  const labelFont = `10px ${SANS}`;
  const widths = { true: textWidth("true", labelFont), false: textWidth("false", labelFont) };
  for (const node of nodes) {
    if (node.leaf || node.collapsed) continue;
    const from = position(node);
    const kids = [[nodeOf(node.left), "true"], [nodeOf(node.right), "false"]];
    // Both labels at the same point of their edges, 40% of the way down, centred on them; where the
    // two edges are still too close there for "true" and "false" side by side (a dense subtree),
    // each on the outer side of its own edge instead, so that they never read as one phrase.
    const t = 0.4, along = 3 * (1 - t) * t * t + t * t * t;
    const spread = position(kids[1][0]).x - position(kids[0][0]).x;
    const dense = spread * along < (widths.true + widths.false) / 2 + 16;
    for (const [child, label] of kids) {
      const to = position(child);
      const y0 = from.y + BRANCH_H / 2, y1 = to.y - (child.leaf ? LEAF_H : BRANCH_H) / 2 - 1;
      const mid = (y0 + y1) / 2;
      const hot = onPath.has(node.id) && onPath.has(child.id);
      edges.append(svg("path", {
        d: `M${from.x},${y0} C${from.x},${mid} ${to.x},${mid} ${to.x},${y1}`,
        class: hot ? "edge on-path" : "edge",
        "stroke-width": edgeWidth(child).toFixed(2),
      }));
      const ly = y0 + (mid - y0) * 3 * (1 - t) * t + (y1 - y0) * t * t * t;
      const lx = from.x + (to.x - from.x) * along;
      const side = label === "true" ? -1 : 1; // the left edge's label to its left, the right one's to its right
      const offset = dense ? side * (edgeWidth(child) / 2 + 4) : 0;
      labels.append(svg("text", {
        x: lx + offset, y: ly + 3.5, text: label,
        class: dense ? `edge-label ${side < 0 ? "outer-left" : "outer-right"}` : "edge-label",
      }));
    }
  }
  for (const node of nodes) boxes.append(drawNode(node, onPath));
  tree.replaceChildren(edges, labels, boxes);
  for (const text of tree.querySelectorAll("text[data-fit]")) fitText(text, Number(text.dataset.fit));
  if (refit || !view) fit();
  else applyView();
}

function drawNode(node, onPath) {
  const { x, y } = position(node);
  const w = node.leaf ? G.leafW : G.branchW, h = node.leaf ? LEAF_H : BRANCH_H;
  const classes = ["node", node.leaf ? "leaf" : "branch"];
  if (node.id === selected) classes.push("selected");
  if (onPath.has(node.id)) classes.push("on-path");
  if (node.empty) classes.push("empty");
  const describe = node.leaf
    ? `leaf ${node.id}: action ${node.action_name}`
    : `branch ${node.id}: ${node.feature_name} < ${fmt(node.threshold)}`;
  const g = svg("g", {
    class: classes.join(" "),
    dataset: { node: node.id },
    tabindex: "0",
    role: "button",
    "aria-label": describe + (node.id === selected ? " (selected)" : ""),
    "aria-pressed": node.id === selected ? "true" : "false",
    transform: `translate(${x},${y})`,
  });
  const tip = [describe];
  if (node.share !== null) tip.push(`${pct(node.share)} of all visits`);
  if (node.empty) tip.push("no state reaches this node");
  if (node.leaf && node.action !== node.greedy) tip.push(`edited: its highest Q is ${actionName(node.greedy)}'s`);
  g.append(svg("title", { text: tip.join("\n") }));
  if (node.id === selected) {
    g.append(svg("rect", { class: "ring", x: -w / 2 - 5, y: -h / 2 - 5, width: w + 10, height: h + 10, rx: node.leaf ? 14 : 7 }));
  }
  const box = svg("rect", { class: "box", x: -w / 2, y: -h / 2, width: w, height: h, rx: node.leaf ? 10 : 4 });
  if (node.leaf) box.setAttribute("fill", node.colour);
  g.append(box);
  // The id on the corner away from the incoming edge (a left child's edge comes from the right).
  const parent = node.parent === null ? null : nodeOf(node.parent);
  const leftChild = parent === undefined || parent === null || parent.left === node.id;
  g.append(svg("text", {
    class: leftChild ? "node-id at-start" : "node-id at-end", x: leftChild ? -w / 2 + 1 : w / 2 - 1, y: -h / 2 - 9,
    text: `#${node.id}`,
  }));
  if (node.leaf) {
    g.append(svg("text", { class: "leaf-name", x: 0, y: 4.5, text: node.action_name, dataset: { fit: w - 8 } }));
    let line = h / 2 + 16;
    if (node.share !== null) {
      g.append(svg("text", { class: "share", x: 0, y: line, text: pct(node.share, node.share < 0.1 ? 1 : 0) }));
      line += 13;
    }
    if (node.action !== node.greedy) g.append(svg("text", { class: "edited-mark", x: 0, y: line, text: "\u270e edited" }));
  } else {
    g.append(svg("text", { class: "feature", x: 0, y: -3.5, text: node.feature_name, dataset: { fit: w - 8 } }));
    g.append(svg("text", { class: "threshold", x: 0, y: 12, text: `< ${fmt(node.threshold)}` }));
    if (node.collapsed) {
      // Its subtree is not drawn: a marker under it opens it.
      const more = svg("g", { class: "more", dataset: { open: node.id }, role: "button", tabindex: "0",
        "aria-label": `open the subtree of node ${node.id} (${node.size} nodes)` });
      more.append(svg("title", { text: `open the subtree under node ${node.id}: ${node.size} nodes` }));
      more.append(svg("text", { x: 0, y: h / 2 + 16, text: `\u25b8 ${node.size.toLocaleString("en")} nodes` }));
      const open = (event) => { event.stopPropagation(); openSubtree(node.id, node.id); };
      more.addEventListener("click", open);
      more.addEventListener("keydown", (event) => { if (event.key === "Enter" || event.key === " ") open(event); });
      g.append(more);
    }
  }
  g.addEventListener("click", () => select(node.id));
  g.addEventListener("keydown", (event) => {
    if (event.key === "Enter" || event.key === " ") {
      event.preventDefault();
      select(node.id);
    }
  });
  return g;
}

function fitText(text, width) {
  // Cut a name that does not fit its box, ending in an ellipsis (the full name is in the tooltip).
  const full = text.textContent;
  if (text.getComputedTextLength() <= width) return;
  let keep = full.length;
  while (keep > 1 && text.getComputedTextLength() > width) {
    keep -= 1;
    text.textContent = full.slice(0, keep) + "\u2026";
  }
}

// Pan and zoom: the viewBox moves; the drawing is never redrawn for it.
function fit() {
  const box = $("tree-box");
  const width = box.clientWidth || 800;
  const scale = Math.min(width / content.w, 1.2);
  const maxHeight = Math.max(260, window.innerHeight * 0.62);
  const height = Math.max(220, Math.min(content.h * scale, maxHeight));
  $("tree").style.height = `${Math.round(height)}px`;
  $("text").style.height = `${Math.round(height) - 22}px`;
  view = { x: 0, y: 0, w: content.w, h: content.h };
  applyView();
}

function applyView() {
  $("tree").setAttribute("viewBox", `${view.x} ${view.y} ${view.w} ${view.h}`);
}

function zoom(factor, cx, cy) {
  if (!view) return;
  const px = cx === undefined ? view.x + view.w / 2 : cx;
  const py = cy === undefined ? view.y + view.h / 2 : cy;
  const w = Math.min(Math.max(view.w * factor, content.w / 12), content.w * 4);
  const k = w / view.w;
  view = { x: px - (px - view.x) * k, y: py - (py - view.y) * k, w, h: view.h * k };
  applyView();
}

function svgPoint(event) {
  const tree = $("tree");
  const rect = tree.getBoundingClientRect();
  const scale = Math.max(view.w / rect.width, view.h / rect.height); // "meet": the larger ratio
  const offsetX = (rect.width * scale - view.w) / 2, offsetY = (rect.height * scale - view.h) / 2;
  return {
    x: view.x + (event.clientX - rect.left) * scale - offsetX,
    y: view.y + (event.clientY - rect.top) * scale - offsetY,
    scale,
  };
}

function setUpPanZoom() {
  const tree = $("tree");
  tree.setAttribute("preserveAspectRatio", "xMidYMid meet");
  tree.addEventListener("wheel", (event) => {
    if (!view || !(event.ctrlKey || event.metaKey)) return; // a plain wheel scrolls the page
    event.preventDefault();
    const p = svgPoint(event);
    zoom(event.deltaY > 0 ? 1.15 : 1 / 1.15, p.x, p.y);
  }, { passive: false });
  let drag = null;
  tree.addEventListener("pointerdown", (event) => {
    if (!view || event.button !== 0) return;
    drag = { x: event.clientX, y: event.clientY, view: { ...view }, moved: false, scale: svgPoint(event).scale };
  });
  window.addEventListener("pointermove", (event) => {
    if (!drag) return;
    const dx = event.clientX - drag.x, dy = event.clientY - drag.y;
    if (!drag.moved && Math.hypot(dx, dy) < 4) return;
    drag.moved = true;
    tree.classList.add("panning");
    view = { ...drag.view, x: drag.view.x - dx * drag.scale, y: drag.view.y - dy * drag.scale };
    applyView();
  });
  window.addEventListener("pointerup", () => {
    if (drag && drag.moved) {
      // A drag is not a click on the node it ended over.
      const stop = (event) => { event.stopPropagation(); event.preventDefault(); };
      tree.addEventListener("click", stop, { capture: true, once: true });
      setTimeout(() => tree.removeEventListener("click", stop, { capture: true }), 0);
    }
    drag = null;
    tree.classList.remove("panning");
  });
  $("zoom-in").addEventListener("click", () => zoom(1 / 1.25));
  $("zoom-out").addEventListener("click", () => zoom(1.25));
  $("zoom-fit").addEventListener("click", fit);
  let resizing = null;
  window.addEventListener("resize", () => {
    clearTimeout(resizing);
    resizing = setTimeout(() => S && fit(), 150);
  });
}

// -- the text form --------------------------------------------------------------------------
function showText(show) {
  document.querySelector(".tree-and-text").classList.toggle("text-hidden", !show);
  $("toggle-text").textContent = show ? "Hide text" : "Show text";
  $("toggle-text").setAttribute("aria-pressed", show ? "true" : "false");
  fit();
}

function renderText() {
  const onPath = pathSet();
  const lines = S.policy.text.map((line) => {
    const classes = ["line"];
    if (line.node !== null && line.node === selected) classes.push("sel");
    if (line.node !== null && onPath.has(line.node)) classes.push("path");
    if (line.open !== null) classes.push("open");
    const span = el("span", { class: classes.join(" "), dataset: { node: line.node ?? "", open: line.open ?? "" } }, line.text);
    if (line.open !== null) span.addEventListener("click", () => openSubtree(line.open, line.open));
    else if (line.node !== null) span.addEventListener("click", () => select(line.node));
    return span;
  });
  $("text").replaceChildren(...lines.flatMap((span) => [span, "\n"]));
}

// -- the selected node ----------------------------------------------------------------------
function select(id) {
  if (!index.has(id)) { openSubtree(id, id); return; } // not drawn: draw the tree from it
  selected = id;
  renderTree(false);
  renderText();
  renderNode();
  const line = $("text").querySelector(`.line.sel`);
  if (line) line.scrollIntoView({ block: "nearest" });
}

function pathTo(id) {
  const out = [];
  for (let n = id; n !== null && index.has(n) && n !== viewRoot; n = nodeOf(n).parent) out.unshift(n);
  return [...S.policy.window.path, ...out]; // (the path from the root down to the drawing's first node)
}

function nodeButton(id) {
  return el("button", { type: "button", class: "link", onclick: () => select(id) }, `node ${id}`);
}

function boxTable(node) {
  const root = S.policy.space;
  const rows = S.policy.feature_names.map((name, f) => {
    const [lo, hi] = node.box[f];
    const narrowed = lo !== root[f][0] || hi !== root[f][1];
    return el("tr", { class: narrowed ? "narrowed" : "" },
      el("th", { scope: "row" }, name),
      el("td", {}, bound(lo, true)),
      el("td", {}, bound(hi, false)));
  });
  return el("table", { class: "box-table" },
    el("caption", {}, "States it covers: from \u2264 value < to (bold: narrowed by the tests above)"),
    el("thead", {}, el("tr", {}, el("th", {}, "feature"), el("th", {}, "from"), el("th", {}, "to"))),
    el("tbody", {}, rows));
}

function visitsLine(node) {
  if (node.visits === null) return el("p", { class: "muted" }, "Visits: not recorded in this policy.");
  const parts = [`${pct(node.share)} of all visits`];
  if (node.parent !== null) parts.push(`${pct(node.visits)} of its parent's`);
  return el("p", {}, el("strong", {}, "Visits: "), parts.join(", "), el("span", { class: "muted" }, " (the learner's visit frequencies)"));
}

function actionButtons(current, onPick, verb) {
  return el("div", { class: "action-buttons", role: "group" },
    S.policy.action_names.map((name, a) => {
      const button = el("button", {
        type: "button",
        class: a === current ? "action current" : "action",
        dataset: { action: name },
        disabled: a === current,
        title: a === current ? `already ${name}` : `${verb} ${name}`,
        onclick: () => onPick(a),
      }, swatch(colourOf(a)), name, a === current ? " (now)" : "");
      return button;
    }));
}

function renderNode() {
  const box = $("node-details");
  if (selected === null) {
    box.replaceChildren(el("p", { class: "muted" }, "Click a node in the tree (or a line of the text) to see it and edit it."));
    return;
  }
  const node = nodeOf(selected);
  const parts = [];
  const path = pathTo(node.id);
  if (node.leaf) {
    parts.push(el("h3", {}, swatch(node.colour), `Leaf ${node.id}: action ${node.action_name}`));
  } else {
    parts.push(el("h3", {}, `Branch ${node.id}: ${node.feature_name} < ${fmt(node.threshold)}`));
    parts.push(el("p", {}, "true \u2192 ", nodeButton(node.left), ", false \u2192 ", nodeButton(node.right),
      `; ${node.size} nodes below and including it`));
    if (node.collapsed) {
      parts.push(el("p", {}, el("button", { type: "button", id: "open-subtree", onclick: () => openSubtree(node.id, node.id) },
        `\u25b8 Open its subtree (${node.size.toLocaleString("en")} nodes)`)));
    }
  }
  parts.push(el("p", { class: "path-line" }, "Path: ",
    path.flatMap((id, i) => (i ? [" \u2192 ", id === node.id ? `${id}` : nodeButton(id)] : [id === node.id ? `${id}` : nodeButton(id)]))));
  if (node.empty) parts.push(el("p", { class: "warning-text" }, "No state reaches this node (its box is empty); Simplify removes it."));
  parts.push(visitsLine(node));
  parts.push(boxTable(node));
  if (node.leaf) {
    const best = Math.max(...node.q);
    const rows = node.q.map((q, a) => el("tr", { class: a === node.action ? "taken" : "" },
      el("th", { scope: "row" }, swatch(colourOf(a)), actionName(a)),
      el("td", {}, fmt(q)),
      el("td", { class: "muted" }, [q === best ? "highest" : "", a === node.action ? "taken" : ""].filter(Boolean).join(", "))));
    parts.push(el("table", { class: "q-table" }, el("caption", {}, "Q values (what the learner expects of each action here)"),
      el("tbody", {}, rows)));
    if (node.action !== node.greedy) {
      parts.push(el("p", { class: "muted" }, `\u270e The leaf takes ${node.action_name}, not the action of its highest Q (${actionName(node.greedy)}): it was edited.`));
    }
    parts.push(el("div", { class: "edit-box" }, el("h4", {}, "Set this leaf's action"),
      actionButtons(node.action, (a) => edit({ edit: "set_action", node: node.id, action: actionName(a) }), "take")));
  } else {
    const [lo, hi] = node.box[node.feature];
    const input = el("input", { id: "threshold-input", type: "number", step: "any", value: String(node.threshold), "aria-label": "new threshold" });
    const form = el("form", { class: "inline-form", onsubmit: (event) => {
      event.preventDefault();
      const value = input.value.trim() === "" ? null : Number(input.value);
      if (value === null || !Number.isFinite(value)) {
        notice(`enter a number as the new threshold of ${node.feature_name} (for example ${fmt(node.threshold)})`, "error");
        return;
      }
      edit({ edit: "set_threshold", node: node.id, threshold: value });
    } }, el("label", { for: "threshold-input" }, `${node.feature_name} <`), input, el("button", { type: "submit" }, "Move threshold"));
    parts.push(el("div", { class: "edit-box" }, el("h4", {}, "Move the threshold"), form,
      el("p", { class: "muted" }, `States reaching this branch have ${node.feature_name} in [${bound(lo, true)}, ${bound(hi, false)}); a threshold outside that sends them all one way.`)));
    parts.push(el("div", { class: "edit-box" }, el("h4", {}, `Replace this subtree (${node.size} nodes) by one leaf taking`),
      actionButtons(-1, (a) => edit({ edit: "replace", node: node.id, action: actionName(a) }), "a leaf taking")));
  }
  box.replaceChildren(...parts);
}

// -- editing --------------------------------------------------------------------------------
async function edit(body) {
  await change("/api/edit", { ...body, revision: S.revision, view: viewRoot }, body.node);
}

async function change(path, body, node) {
  if (busy) return;
  busy = true;
  try {
    const answer = await api(path, body);
    const keep = answer.state.policy.n_nodes === S.policy.n_nodes;
    setState(answer.state, { keepSelection: keep });
    if (keep && node !== undefined && node !== null && index.has(node)) select(node);
    if (answer.warning) notice(`${answer.message}. ${answer.warning}`, "warning");
    else notice(answer.message + (keep ? "" : " (node ids renumbered)"), "info");
    await reexplain();
  } catch (e) {
    notice(e.message, "error");
    if (e.status === 409) await load();
  } finally {
    busy = false;
  }
}

function renderHistory() {
  const items = S.history.entries.map((entry) => el("li", {
    class: [entry.current ? "current" : "", entry.undone ? "undone" : ""].join(" ").trim(),
    "aria-current": entry.current ? "step" : null,
  }, entry.text,
  el("span", { class: "muted" }, ` \u2014 ${entry.n_nodes} nodes${entry.undone ? ", undone" : ""}${entry.current ? ", shown" : ""}`)));
  if (S.history.dropped) items.splice(1, 0, el("li", { class: "muted" }, `(${S.history.dropped} earlier edits no longer undoable)`));
  $("history").replaceChildren(...items);
}

// -- explaining -----------------------------------------------------------------------------
function initForms() {
  const names = S.policy.feature_names;
  const root = S.policy.space;
  $("obs-fields").replaceChildren(...names.map((name, f) => {
    const [lo, hi] = root[f];
    const range = lo === null && hi === null ? "any number" : `${bound(lo, true)} \u2026 ${bound(hi, false)}`;
    return el("label", { class: "obs-field" }, el("span", {}, name),
      el("input", { type: "number", step: "any", dataset: { feature: f }, placeholder: range, title: `${name}: ${range}` }));
  }));
  $("position-row").hidden = !S.env.robotnav;
  const d = S.defaults;
  $("eval-steps").value = d.steps;
  $("eval-steps").max = S.limits.max_steps;
  $("eval-epsilon").value = d.epsilon;
  $("eval-seed").value = d.seed;
  $("ep-seed").value = d.episode_seed;
  $("ep-epsilon").value = d.episode_epsilon;
  $("ep-steps").value = d.episode_steps;
  $("ep-steps").max = S.limits.max_episode_steps;
}

function observationInputs() {
  return [...$("obs-fields").querySelectorAll("input")];
}

async function explain(body) {
  try {
    const answer = await api("/api/explain", { ...body, revision: S.revision });
    showExplanation(answer);
  } catch (e) {
    notice(e.message, "error");
    if (e.status === 409 && /changed/.test(e.message)) await load();
  }
}

async function reexplain() {
  if (explanation) await explain({ observation: explanation.observation });
}

function showExplanation(answer) {
  explanation = answer;
  observationInputs().forEach((input, f) => { input.value = String(answer.observation[f]); }); // exact: Explain again gives the same path
  const steps = answer.steps.map((step) => el("li", {},
    el("button", { type: "button", class: "link", onclick: () => select(step.node) }, `node ${step.node}`),
    `: ${step.test} (${step.feature_name} = ${fmt(step.value)}) \u2192 ${step.went_left ? "true" : "false"}, to node ${step.next_node}`));
  steps.push(el("li", { class: "leaf-step" },
    el("button", { type: "button", class: "link", onclick: () => select(answer.leaf) }, `leaf ${answer.leaf}`),
    ": ", swatch(colourOf(answer.action)), el("strong", {}, answer.action_name),
    el("span", { class: "muted" }, `  Q = [${answer.q.map((q) => fmt(q)).join(", ")}]`)));
  $("explanation").replaceChildren(
    el("p", {}, `Explaining ${answer.source}: the tree takes `, el("strong", {}, answer.action_name),
      ` after ${answer.steps.length} test${answer.steps.length === 1 ? "" : "s"} (path highlighted in the tree).`),
    el("ol", { class: "steps" }, steps));
  renderTree(false);
  renderText();
}

function clearExplanation() {
  explanation = null;
  $("explanation").replaceChildren();
  renderTree(false);
  renderText();
}

// -- the effect of the edits ----------------------------------------------------------------
function renderEffect() {
  const env = S.env;
  const form = $("eval-form");
  for (const input of form.querySelectorAll("input, button")) input.disabled = !env.available;
  for (const input of $("episode-fields").querySelectorAll("input")) input.disabled = env.episodes !== null;
  if (!env.available) {
    $("env-line").replaceChildren(el("span", { class: "unavailable" }, `Evaluation is not available: ${env.reason}.`));
  } else {
    const how = env.compiled ? "compiled" : "in Python (this environment has no compiled dynamics)";
    const parts = [`Environment: ${env.description}. Evaluation ${how}, exactly as `, el("code", {}, "cqi eval"), " runs it."];
    if (env.episodes !== null) parts.push(` No episode pictures: ${env.episodes}.`);
    if (env.action_map !== null) parts.push(" No action map (it draws RobotNav's world).");
    $("env-line").replaceChildren(...parts);
  }
  renderEvaluation();
  renderPictures();
}

function evalSettings() {
  const number = (id) => ($(id).value.trim() === "" ? null : Number($(id).value));
  return { steps: number("eval-steps"), epsilon: number("eval-epsilon"), seed: number("eval-seed") };
}

function episodeSettings() {
  const number = (id) => ($(id).value.trim() === "" ? null : Number($(id).value));
  return { seed: number("ep-seed"), epsilon: number("ep-epsilon"), max_steps: number("ep-steps") };
}

async function runEffect() {
  if (busy) return;
  busy = true;
  const button = $("evaluate");
  button.disabled = true;
  button.textContent = "Evaluating\u2026";
  clearNotice();
  try {
    const result = await api("/api/evaluate", evalSettings());
    evaluation = { result, revision: result.revision };
    renderEvaluation();
    pictures = { revision: result.revision, episodes: null, maps: null, message: "drawing\u2026" };
    renderPictures();
    if (S.env.episodes === null) {
      button.textContent = "Drawing episodes\u2026";
      pictures.episodes = await api("/api/episodes", episodeSettings());
      renderPictures();
    }
    if (S.env.action_map === null) {
      button.textContent = "Drawing action maps\u2026";
      pictures.maps = await api("/api/action-maps", {});
    }
    pictures.message = null;
    renderPictures();
  } catch (e) {
    notice(e.message, "error");
    if (pictures) { pictures.message = null; renderPictures(); }
  } finally {
    busy = false;
    button.disabled = !S.env.available;
    button.textContent = "Evaluate original and edited";
  }
}

function changeCell(a, b, digits, unit = "") {
  if (a === null || b === null) return el("td", {}, "\u2013");
  const d = b - a;
  const text = Math.abs(d) < 0.5 * 10 ** -digits ? "same" : `${d > 0 ? "+" : "\u2212"}${Math.abs(d).toFixed(digits)}${unit}`;
  return el("td", { class: d > 0 ? "up" : d < 0 ? "down" : "" }, text);
}

function renderEvaluation() {
  const box = $("eval-result");
  if (!evaluation) {
    box.replaceChildren(S.env.available
      ? el("p", { class: "muted" }, "Press \u201cEvaluate original and edited\u201d to compare the two policies on the same seeds.")
      : "");
    return;
  }
  const { result, revision } = evaluation;
  const o = result.original, e = result.edited, s = result.settings;
  // Each value in full in its tooltip (the shortest text that reads back as the same number).
  const value = (which, field, x, text) => el("td", { dataset: { which, field }, title: x === null ? null : String(x) }, text);
  const row = (label, field, get, show, digits, unit) => el("tr", {},
    el("th", { scope: "row" }, label),
    value("original", field, get(o), show(get(o))),
    value("edited", field, get(e), show(get(e))),
    digits === undefined ? el("td", {}) : changeCell(get(o), get(e), digits, unit));
  const two = (x) => (x === null ? "\u2013" : fmt(x, 2));
  const rate = (r) => (r === null ? null : 100 * r);
  const table = el("table", { class: "compare" },
    el("caption", {}, `${s.steps.toLocaleString("en")} steps at epsilon ${s.epsilon}, seed ${s.seed}: `,
      "both policies meet the same resets and exploration draws"),
    el("thead", {}, el("tr", {}, el("th", {}, ""), el("th", {}, "original"), el("th", {}, "edited"), el("th", {}, "change"))),
    el("tbody", {},
      row("mean reward per episode", "mean", (r) => r.mean_episode_reward, two, 2),
      row("median reward", "median", (r) => r.median_episode_reward, two, 2),
      row("success", "success", (r) => rate(r.success_rate), (x) => (x === null ? "not reported" : `${x.toFixed(1)}%`), 1, " pts"),
      row("episodes", "episodes", (r) => r.n_episodes, (x) => String(x)),
      row("nodes", "nodes", (r) => r.n_nodes, (x) => String(x))));
  const parts = [table];
  const unfinished = [o, e].map((r, i) => (r.n_unfinished ? `${i ? "edited" : "original"}: one unfinished episode (${r.unfinished_steps} steps) not counted` : null)).filter(Boolean);
  if (unfinished.length) parts.push(el("p", { class: "muted small" }, unfinished.join("; ") + "."));
  parts.push(el("p", { class: "muted small" }, "The same numbers as ",
    el("code", {}, `cqi eval ${S.download_name} --steps ${s.steps} --epsilon ${s.epsilon} --seed ${s.seed}`),
    " on the downloaded policy (and on the loaded one for the original)."));
  if (revision !== S.revision) {
    box.classList.add("stale");
    parts.unshift(el("p", { class: "stale-note" }, "The tree has changed since this evaluation: evaluate again to see the effect."));
  } else {
    box.classList.remove("stale");
  }
  box.replaceChildren(...parts);
}

function episodeFigure(name, ep) {
  let outcome;
  if (ep.success === true) outcome = "reached the goal";
  else if (ep.success === false) outcome = "did not reach the goal";
  else outcome = ep.cut ? `stopped after ${ep.steps} steps` : "ended";
  const caption = `${name}: reward ${fmt(ep.reward, 0)} in ${ep.steps} steps, ${outcome}` + (ep.cut && ep.success !== null ? " (picture cut)" : "");
  const alt = `${animate ? "animation" : "last frame"} of one episode of the ${name} policy: ${caption}`;
  return el("figure", { class: "episode" },
    el("img", { src: animate ? ep.gif : ep.last, width: ep.width, height: ep.height, alt }),
    el("figcaption", {}, caption));
}

function renderPictures() {
  const box = $("pictures");
  if (!pictures) { box.replaceChildren(); return; }
  const parts = [];
  if (pictures.episodes) {
    const s = pictures.episodes.settings;
    parts.push(el("div", { class: "pictures-head" },
      el("h3", {}, `One episode of each (seed ${s.seed}, epsilon ${s.epsilon}, at most ${s.max_steps} steps)`),
      el("button", { id: "toggle-animation", type: "button", onclick: () => { animate = !animate; renderPictures(); } },
        animate ? "Show last frames" : "\u25b6 Play")));
    parts.push(el("div", { class: "pair" }, episodeFigure("original", pictures.episodes.original), episodeFigure("edited", pictures.episodes.edited)));
  } else if (S.env.available && S.env.episodes !== null) {
    parts.push(el("p", { class: "unavailable" }, `No episode pictures: ${S.env.episodes}.`));
  }
  if (pictures.maps) {
    const m = pictures.maps;
    const share = m.changed_share;
    parts.push(el("h3", {}, "Where in the world the tree sends the robot"));
    parts.push(el("p", {}, share === 0 ? "The edit changes the action nowhere in the world (with this hole)."
      : `The edit changes the action in ${pct(share)} of the world's positions.`, m.note ? ` ${m.note}.` : ""));
    parts.push(el("div", { class: "pair" },
      el("figure", { class: "map" }, el("img", { src: m.original, alt: "action map of the original policy" })),
      el("figure", { class: "map" }, el("img", { src: m.edited, alt: "action map of the edited policy" }))));
    parts.push(el("p", { id: "map-legend", class: "muted small" },
      "Each cell: the action the tree takes with the robot there. The dashed square is where episodes start "
      + "(the robot is placed uniformly in it); the discs are the goal and the hole."));
  } else if (S.env.available && S.env.action_map !== null && pictures.episodes) {
    parts.push(el("p", { class: "muted" }, `No action map: ${S.env.action_map}.`));
  }
  if (pictures.message) parts.push(el("p", { class: "muted" }, pictures.message));
  if (pictures.revision !== S.revision && (pictures.episodes || pictures.maps)) {
    parts.unshift(el("p", { class: "stale-note" }, "These pictures show the tree before the latest change."));
  }
  box.replaceChildren(...parts);
}

// -- wiring ---------------------------------------------------------------------------------
function setUp() {
  setUpPanZoom();
  $("undo").addEventListener("click", () => change("/api/undo", { revision: S.revision, view: viewRoot }));
  $("redo").addEventListener("click", () => change("/api/redo", { revision: S.revision, view: viewRoot }));
  $("simplify").addEventListener("click", () => edit({ edit: "simplify" }));
  $("explain-form").addEventListener("submit", (event) => {
    event.preventDefault();
    const values = observationInputs().map((input) => (input.value.trim() === "" ? null : Number(input.value)));
    if (values.some((v) => v === null || !Number.isFinite(v))) {
      notice("enter a number for every feature (or pick a state with the buttons)", "error");
      return;
    }
    explain({ observation: values });
  });
  $("explain-start").addEventListener("click", () => {
    if (!S.env.available) { notice(`no start states: ${S.env.reason}`, "error"); return; }
    explain({ start_seed: startSeed });
    startSeed += 1;
  });
  $("explain-node").addEventListener("click", () => {
    if (selected === null) { notice("select a node first (click it in the tree)", "error"); return; }
    explain({ node: selected });
  });
  $("explain-position").addEventListener("click", () => {
    explain({ position: [Number($("pos-x").value), Number($("pos-y").value)] });
  });
  $("explain-clear").addEventListener("click", clearExplanation);
  $("toggle-text").addEventListener("click", () => {
    showText(document.querySelector(".tree-and-text").classList.contains("text-hidden"));
  });
  $("eval-form").addEventListener("submit", (event) => {
    event.preventDefault();
    runEffect();
  });
  document.addEventListener("keydown", (event) => {
    const typing = ["INPUT", "TEXTAREA", "SELECT"].includes(document.activeElement?.tagName);
    if (typing || !S || !(event.ctrlKey || event.metaKey)) return;
    const key = event.key.toLowerCase();
    if (key === "z" && !event.shiftKey && S.history.can_undo) { event.preventDefault(); $("undo").click(); }
    if ((key === "y" || (key === "z" && event.shiftKey)) && S.history.can_redo) { event.preventDefault(); $("redo").click(); }
  });
  const hint = "Edge width and % under a leaf: share of the learner's visits. \u270e: a leaf whose action was edited "
    + "(not its highest Q). Drag to pan, Ctrl+scroll (or pinch) to zoom, Fit to see it all.";
  $("tree-hint").textContent = hint;
  load();
}

document.addEventListener("DOMContentLoaded", setUp);
