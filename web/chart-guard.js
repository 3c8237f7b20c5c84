// Puts a chart's time window back on its data when the browser lost it.
//
// Sent by the dashboard (src/stagectl/web/dashboard/views.py) to each browser,
// like renderer-probe.js. viser's client keeps each chart's x window relative
// to the data's time span and recomputes it from the window it finds whenever
// new data comes. A browser busy enough to render a chart before uPlot has set
// its scale (1 page load in 8 with both CPUs busy, measured) finds no window,
// computes a 1 s one far from the data, and keeps it: the chart stays blank for
// good while data flows. Once a second this finds such a chart (a window that
// is not finite or does not meet the data) and sets the window to the data's
// span; from then on viser's client keeps that one. A window a user zoomed to
// inside the data is left alone.
(() => {
  const heal = () => {
    const points = window.__viserTestpoints;
    const charts = (points && points.uplots) || {};
    for (const entry of Object.values(charts)) {
      const chart = entry && entry.chart;
      const xs = chart && chart.data && chart.data[0];
      if (!xs || xs.length < 2) continue;
      const lo = xs[0];
      const hi = xs[xs.length - 1];
      if (!(hi > lo)) continue;
      const scale = chart.scales && chart.scales.x;
      const min = scale && scale.min;
      const max = scale && scale.max;
      const meets = Number.isFinite(min) && Number.isFinite(max) && max > min && max > lo && min < hi;
      if (!meets) chart.setScale("x", { min: lo, max: hi });
    }
  };
  setInterval(heal, 1000);
})();
