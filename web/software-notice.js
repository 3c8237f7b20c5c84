// Closes viser's "Software WebGL rendering detected" notice as it appears.
//
// Sent by the dashboard (src/stagectl/web/dashboard/views.py) to each browser,
// like renderer-probe.js. On a machine without a GPU the notice would sit over
// the controls for good; the dashboard itself names the renderer (under the
// stage view) and has already chosen the drawing for such a browser.
(() => {
  const close = () => {
    for (const note of document.querySelectorAll(".mantine-Notification-root")) {
      if (!/Software WebGL/i.test(note.textContent || "")) continue;
      const button = note.querySelector("button");
      if (button) button.click();
      else note.remove();
    }
  };
  close();
  new MutationObserver(close).observe(document.body, { childList: true, subtree: true });
  setTimeout(() => close(), 2000);
})();
