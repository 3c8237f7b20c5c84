// Sample-to-browser latency, measured in the page (benchmarks/dashboard_latency.py).
//
// The dashboard writes the newest tick's wall-clock time into a probe element
// (data-wall-ms) at every refresh. This watches the DOM and records, for each
// new stamp, how long after the tick the page showed it. Browser and daemon
// share the machine's clock. Evaluated in the page as one expression.
(() => {
  const out = [];
  window.__stagectlLatency = out;
  let last = null;
  const check = () => {
    const el = document.querySelector("[data-stagectl=sample]");
    const stamp = el && el.getAttribute("data-wall-ms");
    if (stamp && stamp !== last) {
      last = stamp;
      out.push(performance.timeOrigin + performance.now() - parseFloat(stamp));
    }
  };
  new MutationObserver(check).observe(document.body, {
    subtree: true,
    childList: true,
    attributes: true,
    attributeFilter: ["data-wall-ms"],
  });
  return true;
})();
