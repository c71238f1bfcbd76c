// apfjax report: the interactive parts of report.html (heatmaps, table, distributions,
// comparisons), drawn with Vega-Lite from the data embedded in the page. No request
// leaves the page: every library is inlined above this script.
(function () {
  "use strict";
  const D = JSON.parse(document.getElementById("apfjax-data").textContent);
  const COLORS = { reached: "rgb(46,160,67)", collided: "rgb(220,50,47)", timeout: "rgb(255,153,0)" };
  const EMBED = { actions: false, renderer: "svg", tooltip: { theme: "light" } };
  const pending = [];
  window.apfjaxReport = { views: {}, data: D };

  function el(tag, attrs, children) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) {
      if (k === "text") e.textContent = v;
      else if (k === "class") e.className = v;
      else e.setAttribute(k, v);
    }
    for (const c of children || []) e.appendChild(c);
    return e;
  }

  function num(v, rate) {
    if (v === null || v === undefined) return "\u2013";
    if (typeof v !== "number") return String(v);
    if (rate) return v.toFixed(3);
    if (Number.isInteger(v)) return String(v);
    if (Math.abs(v) >= 1e4) return v.toFixed(0);
    if (v !== 0 && Math.abs(v) < 1e-3) return v.toExponential(2);
    return String(+v.toPrecision(4));
  }

  function embed(id, target, spec) {
    const job = vegaEmbed(target, spec, EMBED).then(function (result) {
      window.apfjaxReport.views[id] = result.view;
      return result.view;
    });
    job.catch(function (err) { console.error("apfjax report: " + id + ": " + err); });
    return job;
  }

  // ------------------------------------------------------------------ heatmap panels

  function selectorsOf(panel, onChange, facet) {
    const state = panel.selectors.map(function () { return 0; });
    const box = el("div", { class: "controls" });
    panel.selectors.forEach(function (s, k) {
      if (s.values.length < 2 || k === facet) return;  // the facet's values are all drawn
      const select = el("select", { name: s.name, "aria-label": s.name });
      s.labels.forEach(function (label, i) { select.appendChild(el("option", { value: String(i), text: label })); });
      select.addEventListener("change", function () { state[k] = +select.value; onChange(); });
      box.appendChild(el("label", {}, [el("span", { text: s.name + " " }), select]));
    });
    return { state: state, box: box };
  }

  function cellRows(panel, state, kind) {
    const f = panel.fields, nsel = panel.selectors.length;
    const at = {};
    f.forEach(function (name, i) { at[name] = i; });
    const rows = [];
    for (const c of panel.cells) {
      let ok = true;
      for (let k = 0; k < nsel; k++) if (c[k] !== state[k]) { ok = false; break; }
      if (!ok) continue;
      const r = { xl: panel.xs[c[at.xi]], yl: panel.ys[c[at.yi]], value: c[at.value], text: c[at.text], runs: c[at.runs] };
      const lo = c[at.lo], hi = c[at.hi];
      r.ci = lo === null || hi === null ? "\u2013" : "[" + num(lo, true) + ", " + num(hi, true) + "]";
      if (kind === "difference") {
        r.ci = lo === null || hi === null ? "\u2013" : "[" + num(lo, panel.rate) + ", " + num(hi, panel.rate) + "]";
        r.a = num(c[at.a], panel.rate); r.b = num(c[at.b], panel.rate); r.only_a = c[at.only_a]; r.only_b = c[at.only_b];
        r.p = pvalue(c[at.p]);
        r.vtext = c[at.value] === null ? "\u2013" : (c[at.value] >= 0 ? "+" : "") + num(c[at.value], panel.rate);
      } else {
        r.vtext = c[at.value] === null ? "no value" : num(c[at.value], D.heatmaps.rates.indexOf(panel.selectors[0].values[state[0]]) >= 0);
      }
      panel.selectors.forEach(function (s, k) { r["s" + k] = s.labels[state[k]]; });
      rows.push(r);
    }
    return rows;
  }

  function heatmapSpec(panel, state, kind, width) {
    const rows = cellRows(panel, state, kind);
    let domain, scheme, legend, valueTitle, reverse = false;
    if (kind === "difference") {
      // blue where A is better: the scale runs red to blue, reversed where lower is better
      domain = panel.domain; scheme = "redblue"; legend = panel.legend; valueTitle = "A \u2212 B"; reverse = panel.reverse;
    } else {
      // one colour rule: yellow is better on every map (the scale reversed where lower is better)
      const metric = panel.selectors[0].values[state[0]];
      domain = D.heatmaps.scales[metric]; scheme = "viridis"; valueTitle = panel.selectors[0].labels[state[0]];
      legend = (D.heatmaps.legends || {})[metric] || valueTitle; reverse = (D.heatmaps.lower_better || []).indexOf(metric) >= 0;
    }
    const tooltip = [];
    if (panel.x) tooltip.push({ field: "xl", title: panel.x });
    if (panel.y) tooltip.push({ field: "yl", title: panel.y });
    panel.selectors.forEach(function (s, k) { if (s.name !== "metric") tooltip.push({ field: "s" + k, title: s.name }); });
    tooltip.push({ field: "vtext", title: valueTitle });
    if (kind === "difference") {
      const what = panel.rate ? panel.measure + " rate " : "median " + panel.measure + " ";
      tooltip.push({ field: "ci", title: panel.rate ? "95% interval (Newcombe)" : "95% interval (median of A \u2212 B)" },
        { field: "a", title: what + "A" }, { field: "b", title: what + "B" }, { field: "runs", title: "paired scenes" },
        { field: "only_a", title: panel.rate ? "only A " + panel.measure : "A higher" },
        { field: "only_b", title: panel.rate ? "only B " + panel.measure : "B higher" }, { field: "p", title: panel.test });
    } else {
      tooltip.push({ field: "ci", title: "95% Wilson interval" }, { field: "runs", title: "runs" });
    }
    const light = kind === "difference"
      ? "datum.value !== null && abs(datum.value) < " + 0.6 * domain[1]
      : "datum.value !== null && (" + (reverse ? domain[1] + " - datum.value" : "datum.value - " + domain[0]) + ") / "
        + (domain[1] - domain[0]) + " > 0.6";
    const nx = panel.xs.length, ny = panel.ys.length;
    return {
      $schema: "https://vega.github.io/schema/vega-lite/v6.json",
      width: Math.max(MIN_MAP, Math.min(width || 900, 64 * nx)), height: Math.max(36, Math.min(640, 34 * ny)),
      data: { values: rows },
      encoding: {
        x: { field: "xl", type: "ordinal", sort: panel.xs, title: panel.xlabel || null, axis: { labelAngle: 0 } },
        y: { field: "yl", type: "ordinal", sort: panel.ys.slice().reverse(), title: panel.ylabel || null, axis: panel.y ? {} : null },
        tooltip: tooltip,
      },
      layer: [
        { mark: { type: "rect" },
          encoding: { color: { condition: { test: "datum.value === null", value: "#d3d3d3" }, field: "value", type: "quantitative",
            scale: { domain: domain, scheme: scheme, reverse: reverse },
            // the metric, then its colour rule "(... is better: yellow)" on a line of its own
            title: String(legend).split(/ (?=\()/), legend: { titleLimit: 400 } } } },
        { mark: { type: "text", fontSize: 11 },
          encoding: { text: { field: "text" }, color: { condition: { test: light, value: "black" }, value: "white" } } },
      ],
      config: { view: { stroke: null }, axis: { labelFontSize: 11, titleFontSize: 12 } },
    };
  }

  // Small multiples: every value of the first of these axes a panel has (2 to MULTIPLES of
  // them) gets a map of its own, side by side, each at least MIN_MAP pixels wide.
  const FACETS = ["restore", "source", "variant", "collision_check", "K"];
  const MULTIPLES = 4, MIN_MAP = 300;

  function facetOf(panel) {
    for (const name of FACETS) {
      const k = panel.selectors.findIndex(function (s) { return s.name === name; });
      if (k > 0 && panel.selectors[k].values.length >= 2 && panel.selectors[k].values.length <= MULTIPLES) return k;
    }
    return -1;
  }

  function heatmapPanel(panel, parent, kind) {
    const box = el("div", { class: "panel", id: panel.id, "data-kind": kind });
    const heading = el("h3", { text: kind === "difference" ? panel.legend : "variant " + panel.variant });
    const facet = facetOf(panel);
    const controls = selectorsOf(panel, draw, facet);
    if (heading.textContent) box.appendChild(heading);
    box.appendChild(controls.box);
    const values = facet < 0 ? [null] : panel.selectors[facet].values.map(function (_, i) { return i; });
    const row = el("div", { class: "multiples" });
    const maps = values.map(function (v) {
      const cell = el("div", { class: "multiple" });
      if (v !== null) cell.appendChild(el("h4", { class: "facet", text: panel.selectors[facet].name + " = " + panel.selectors[facet].labels[v] }));
      const title = el("pre", { class: "map-title" });
      const chart = el("div", { class: "chart" });
      cell.appendChild(title);
      cell.appendChild(chart);
      row.appendChild(cell);
      return { v: v, title: title, chart: chart };
    });
    box.appendChild(row);
    parent.appendChild(box);
    // what each map may take of the page's width (main is at most 1,400 px), never below MIN_MAP
    const width = Math.max(MIN_MAP, Math.floor((Math.min(1400, document.documentElement.clientWidth) - 120) / values.length) - 110);
    function draw() {
      return Promise.all(maps.map(function (m, i) {
        const state = controls.state.slice();
        if (m.v !== null) state[facet] = m.v;
        m.title.textContent = panel.titles[state.join(",")] || "";
        return embed(i ? panel.id + "/" + i : panel.id, m.chart, heatmapSpec(panel, state, kind, width));
      }));
    }
    return draw();
  }

  // ------------------------------------------------------------------ sortable, filterable tables

  // A rate sorts best first: high success, low collision / timeout; other columns ascending.
  function firstDirection(c) {
    if (/^(collision_rate|timeout_rate|below_reference_runs)$/.test(c)) return 1;
    return /(rate|success|_a|_b)/.test(c) && !/ci_/.test(c) ? -1 : 1;
  }

  function pvalue(p) { return p === null ? "\u2013" : (p === 0 ? "< 1e-300" : p.toPrecision(3)); }

  function table(spec, parent, id, rateColumns, initialFilter) {
    const SHOWN = 300;
    const box = el("div", { class: "table-box", id: id });
    const filter = el("input", { type: "search", placeholder: "filter: words, or column=value, column>0.5, column<10", "aria-label": "filter rows" });
    const count = el("span", { class: "count" });
    const tableEl = el("table", { class: "sortable" });
    const head = el("tr");
    const body = el("tbody");
    tableEl.appendChild(el("thead", {}, [head]));
    tableEl.appendChild(body);
    box.appendChild(el("div", { class: "controls" }, [filter, count]));
    box.appendChild(el("div", { class: "scroll" }, [tableEl]));
    parent.appendChild(box);
    const cols = spec.columns;
    const rates = new Set(rateColumns || []);
    let sortCol = -1, sortDir = 1;
    cols.forEach(function (c, j) {
      const th = el("th", { scope: "col", "data-column": c, tabindex: "0", title: "sort by " + c }, [el("span", { text: c })]);
      th.addEventListener("click", function () { sortDir = sortCol === j ? -sortDir : firstDirection(c); sortCol = j; render(); });
      th.addEventListener("keydown", function (e) { if (e.key === "Enter") th.click(); });
      head.appendChild(th);
    });
    const text = spec.rows.map(function (r) {
      return r.map(function (v, j) { return cols[j] === "p" || cols[j] === "p_holm" ? pvalue(v) : num(v, rates.has(cols[j])); });
    });
    const problem = el("span", { class: "problem" });
    box.querySelector(".controls").appendChild(problem);
    if (initialFilter) filter.value = initialFilter;
    // The filter: words (in any cell), or COLUMN OP VALUE with OP one of = != < <= > >= (spaces allowed around OP).
    function parse() {
      const q = filter.value.trim().toLowerCase().replace(/\s*(!=|<=|>=|=|<|>)\s*/g, "$1");
      const terms = [], bad = [];
      for (const tok of q ? q.split(/\s+/) : []) {
        const m = tok.match(/^([a-z0-9_]+)(!=|<=|>=|=|<|>)(.*)$/);
        if (!m) { terms.push({ word: tok }); continue; }
        const j = cols.indexOf(m[1]);
        if (j < 0) { bad.push(tok + " (no column " + m[1] + ")"); continue; }
        if (m[3] === "" || (m[2] !== "=" && m[2] !== "!=" && isNaN(+m[3]))) { bad.push(tok + " (needs a number)"); continue; }
        terms.push({ j: j, op: m[2], value: m[3] });
      }
      problem.textContent = bad.length ? "not understood, left out: " + bad.join(", ") : "";
      return terms;
    }
    function matches(i, terms) {
      return terms.every(function (t) {
        if (t.word !== undefined) return text[i].some(function (s) { return String(s).toLowerCase().indexOf(t.word) >= 0; });
        const v = spec.rows[i][t.j], x = +t.value;
        const equal = String(text[i][t.j]).toLowerCase() === t.value || (typeof v === "number" && !isNaN(x) && v === x);
        if (t.op === "=") return equal;
        if (t.op === "!=") return !equal;
        if (typeof v !== "number") return false;
        return t.op === "<" ? v < x : t.op === "<=" ? v <= x : t.op === ">" ? v > x : v >= x;
      });
    }
    function render() {
      const terms = parse();
      let order = [];
      for (let i = 0; i < spec.rows.length; i++) if (matches(i, terms)) order.push(i);
      if (sortCol >= 0) {
        order.sort(function (a, b) {
          const x = spec.rows[a][sortCol], y = spec.rows[b][sortCol];
          if (x === y) return a - b;
          if (x === null) return 1;
          if (y === null) return -1;
          return (x < y ? -1 : 1) * sortDir;
        });
      }
      head.querySelectorAll("th").forEach(function (th, j) {
        th.setAttribute("aria-sort", j === sortCol ? (sortDir > 0 ? "ascending" : "descending") : "none");
      });
      body.textContent = "";
      const frag = document.createDocumentFragment();
      order.slice(0, SHOWN).forEach(function (i) {
        frag.appendChild(el("tr", {}, text[i].map(function (s, j) { return el("td", { text: s, class: typeof spec.rows[i][j] === "number" ? "n" : "" }); })));
      });
      body.appendChild(frag);
      count.textContent = order.length + " of " + spec.rows.length + " rows" + (order.length > SHOWN ? " (the first " + SHOWN + " shown)" : "")
        + (spec.total > spec.kept ? "; the page holds " + spec.kept + " of the summary's " + spec.total + " rows (the best and the worst by success rate)" : "");
    }
    filter.addEventListener("input", render);
    render();
    return { render: render, sortBy: function (c, dir) { sortCol = cols.indexOf(c); sortDir = dir; render(); } };
  }

  // ------------------------------------------------------------------ distributions

  function distributions(parent) {
    const dist = D.distributions;
    const state = { source: 0, variant: 0, mode: "histogram" };
    const controls = el("div", { class: "controls" });
    function choice(name, labels, key) {
      if (labels.length < 2) return;
      const select = el("select", { name: name, "aria-label": name });
      labels.forEach(function (l, i) { select.appendChild(el("option", { value: String(i), text: l })); });
      select.addEventListener("change", function () { state[key] = key === "mode" ? labels[+select.value] : +select.value; draw(); });
      controls.appendChild(el("label", {}, [el("span", { text: name + " " }), select]));
    }
    choice("source", dist.sources, "source");
    choice("variant", dist.variants, "variant");
    choice("show", ["histogram", "ECDF"], "mode");
    parent.appendChild(controls);
    const grid = el("div", { class: "charts" });
    parent.appendChild(grid);
    const boxes = dist.metrics.map(function (m) {
      const b = el("div", { class: "chart", id: "distribution-" + m.name });
      grid.appendChild(b);
      return b;
    });
    function values(m) {
      const out = [];
      const key = dist.sources[state.source] + "|" + dist.variants[state.variant] + "|" + m.name + "|";
      for (const outcome of dist.outcomes) {
        const counts = dist.counts[key + outcome];
        if (!counts) continue;
        const total = counts.reduce(function (a, b) { return a + b; }, 0);
        if (!total) continue;
        if (state.mode === "histogram") {
          counts.forEach(function (n, i) { if (n) out.push({ b0: m.edges[i], b1: m.edges[i + 1], count: n, outcome: outcome }); });
        } else {
          let run = 0;
          out.push({ x: m.edges[0], p: 0, outcome: outcome, runs: total });
          counts.forEach(function (n, i) { run += n; out.push({ x: m.edges[i + 1], p: run / total, outcome: outcome, runs: total }); });
        }
      }
      return out;
    }
    function spec(m) {
      const color = { field: "outcome", type: "nominal", scale: { domain: dist.outcomes, range: dist.outcomes.map(function (o) { return COLORS[o]; }) } };
      const data = values(m);
      const title = { text: m.label, subtitle: data.length ? m.covers : m.covers + ": none in this selection" };
      const xscale = { domain: [m.edges[0], m.edges[m.edges.length - 1]], nice: false, zero: false };
      const xaxis = { labelOverlap: true, labelFlush: true };
      if (!data.length) {  // nothing to draw: a note in the chart's place (an empty scale's extent would be infinite)
        return { $schema: "https://vega.github.io/schema/vega-lite/v6.json", width: 300, height: 160, title: title,
          data: { values: [{ note: "no runs in this selection" }] }, mark: { type: "text", fontSize: 12, color: "#5b6470" },
          encoding: { text: { field: "note" } } };
      }
      if (state.mode === "histogram") {
        return { $schema: "https://vega.github.io/schema/vega-lite/v6.json", width: 300, height: 160, title: title, data: { values: data },
          mark: { type: "bar", binSpacing: 0 },
          encoding: { x: { field: "b0", type: "quantitative", bin: { binned: true }, title: m.label, scale: xscale, axis: xaxis }, x2: { field: "b1" },
            y: { field: "count", type: "quantitative", stack: true, title: "runs" }, color: color,
            tooltip: [{ field: "outcome" }, { field: "b0", title: "from", format: ".4~g" }, { field: "b1", title: "to", format: ".4~g" }, { field: "count", title: "runs" }] } };
      }
      return { $schema: "https://vega.github.io/schema/vega-lite/v6.json", width: 300, height: 160, title: title, data: { values: data },
        mark: { type: "line", interpolate: "step-after" },
        encoding: { x: { field: "x", type: "quantitative", title: m.label, scale: xscale, axis: xaxis }, y: { field: "p", type: "quantitative", title: "fraction of runs \u2264 x" },
          color: color, tooltip: [{ field: "outcome" }, { field: "x", format: ".4~g" }, { field: "p", title: "fraction", format: ".3f" }, { field: "runs" }] } };
    }
    function draw() {
      return Promise.all(dist.metrics.map(function (m, i) { return embed("distribution-" + m.name, boxes[i], spec(m)); }));
    }
    return draw();
  }

  // ------------------------------------------------------------------ the page

  // What the page scrolls to (a link of the bar, an anchor) lands below the sticky bar, however many lines it takes.
  function navHeight() {
    const nav = document.querySelector("nav");
    if (nav) document.documentElement.style.setProperty("--nav-height", nav.offsetHeight + "px");
  }
  navHeight();
  window.addEventListener("resize", navHeight);

  const heatmaps = document.getElementById("heatmap-panels");
  D.heatmaps.panels.forEach(function (p) { pending.push(heatmapPanel(p, heatmaps, "heatmap")); });
  const pooledFirst = D.table.columns.indexOf("source") >= 0 ? "source=all" : "";  // several sources: the pooled rows first
  window.apfjaxReport.summary = table(D.table, document.getElementById("summary-table"), "summary", D.table.rates, pooledFirst);
  window.apfjaxReport.summary.sortBy("success_rate", -1);  // best first
  pending.push(distributions(document.getElementById("distribution-charts")));
  D.comparisons.forEach(function (c, k) {
    const box = document.getElementById("comparison-" + k);
    c.panels.forEach(function (p) { pending.push(heatmapPanel(p, box.querySelector(".maps"), "difference")); });
    table(c.table, box.querySelector(".rows"), "comparison-table-" + k, []);
  });
  Promise.all(pending).then(
    function () { document.body.setAttribute("data-ready", "1"); },
    function () { document.body.setAttribute("data-ready", "error"); });
})();
