// Which WebGL renderer this browser has, told to the dashboard.
//
// The dashboard (src/stagectl/web/dashboard/views.py) sends this to each
// browser as it connects, through viser's RunJavascriptMessage (the way viser
// itself loads plotly.js), with __STAGECTL_REPORT_UUID__ replaced by the id
// of a hidden text input. The script names the renderer (SwiftShader or
// llvmpipe means no GPU) and writes it into that input as viser's own client
// would: the server then picks the view this browser can afford.
(() => {
  const uuid = "__STAGECTL_REPORT_UUID__";
  let renderer = "none";
  try {
    const gl = document.createElement("canvas").getContext("webgl");
    if (gl) {
      const info = gl.getExtension("WEBGL_debug_renderer_info");
      renderer = String(gl.getParameter(info ? info.UNMASKED_RENDERER_WEBGL : gl.RENDERER));
      const lose = gl.getExtension("WEBGL_lose_context");
      if (lose) lose.loseContext(); // give the context back: browsers allow only a few
    }
  } catch (err) {
    renderer = "none (" + err + ")";
  }
  // viser's client exposes its sender once its canvas is up; wait for it (10 s at most).
  let tries = 0;
  const report = () => {
    const viserMutable = window.__viserMutable;
    if (viserMutable && typeof viserMutable.sendMessage === "function") {
      viserMutable.sendMessage({ type: "GuiUpdateMessage", uuid: uuid, updates: { value: renderer } });
    } else if (++tries < 100) {
      setTimeout(report, 100);
    }
  };
  report();
})();
