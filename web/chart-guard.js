// Keeps each chart's time window on its data when the browser loses it.
//
// Sent by the dashboard (src/stagectl/web/dashboard/views.py) to each browser,
// like renderer-probe.js. viser's client keeps each chart's x window relative
// to the data's time span: when new data comes it reads the window uPlot holds
// and sets the next one in proportion. uPlot applies a window later, in a
// microtask, so a busy browser that handles two data updates in one task reads
// a window uPlot has not applied yet, and two things follow, for good:
// - a chart rendered before uPlot set any window finds none, computes a 1 s one
//   far from the data and stays blank while data flows (1 page load in 8 with
//   both CPUs busy, measured);
// - a chart whose window was one update behind keeps a window that ends short
//   of the newest samples: the last part of a move is never drawn, nor counted
//   in the y range.
// Four times a second this puts such a window back on the data's whole span:
// always where the window misses the data, and where it is short of the data
// unless the user chose that window. A user chooses one by dragging a zoom or
// double-clicking back to the whole (the window as it stands once the gesture
// has ended is the user's); the guard never moves a window while the mouse is
// down on its chart.
(() => {
  const EPS = 1e-6; // of the span: viser's proportional window drifts by an ulp or so
  const guarded = (chart) => {
    if (chart.__stagectlGuard) return chart.__stagectlGuard;
    // pressedAt: when the mouse went down on the chart (0: it is up); from: the
    // window then, so that a click which changes no window changes no choice
    const state = { chosen: false, pressedAt: 0, from: null };
    const settle = () =>
      setTimeout(() => {
        const scale = chart.scales.x;
        const moved = !state.from || state.from[0] !== scale.min || state.from[1] !== scale.max;
        state.pressedAt = 0;
        state.from = null;
        if (moved) state.chosen = !wholeSpan(chart);
      }, 0);
    const over = chart.over || chart.root;
    if (over) {
      over.addEventListener("mousedown", () => {
        state.pressedAt = performance.now();
        state.from = [chart.scales.x.min, chart.scales.x.max];
      });
      over.addEventListener("dblclick", settle);
    }
    // a drag may end outside the chart
    document.addEventListener("mouseup", () => { if (state.pressedAt) settle(); });
    chart.__stagectlGuard = state;
    return state;
  };
  const span = (chart) => {
    const xs = chart.data && chart.data[0];
    if (!xs || xs.length < 2) return null;
    const lo = xs[0];
    const hi = xs[xs.length - 1];
    return hi > lo ? { lo, hi } : null;
  };
  const wholeSpan = (chart) => {
    const s = span(chart);
    const scale = chart.scales && chart.scales.x;
    if (!s || !scale) return true;
    const tol = EPS * (s.hi - s.lo);
    return Math.abs(scale.min - s.lo) <= tol && Math.abs(scale.max - s.hi) <= tol;
  };
  // how many times the guard has looked, for a test to wait on a look, not a time
  window.__stagectlChartGuardLooks = 0;
  const heal = () => {
    window.__stagectlChartGuardLooks += 1;
    const points = window.__viserTestpoints;
    const charts = (points && points.uplots) || {};
    for (const entry of Object.values(charts)) {
      const chart = entry && entry.chart;
      if (!chart) continue;
      const state = guarded(chart);
      const s = span(chart);
      // a mouse-up the page never saw (focus lost mid-drag) holds the guard 10 s at most
      if (!s || (state.pressedAt && performance.now() - state.pressedAt < 10000)) continue;
      const scale = chart.scales && chart.scales.x;
      const min = scale && scale.min;
      const max = scale && scale.max;
      const meets = Number.isFinite(min) && Number.isFinite(max) && max > min && max > s.lo && min < s.hi;
      if (!meets || (!state.chosen && !wholeSpan(chart))) {
        chart.setScale("x", { min: s.lo, max: s.hi });
        state.chosen = false;
      }
    }
  };
  setInterval(heal, 250);
})();
