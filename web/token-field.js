// Masks the dashboard's token field as a password field: viser has no such input.
//
// The dashboard (src/stagectl/web/dashboard/controls.py) sends this to each
// operator-capable browser as it connects, as it sends renderer-probe.js.
// viser's client may render the field again at any time, so an observer puts
// the mask back whenever the page changes.
(() => {
  const mask = () => {
    for (const label of document.querySelectorAll("label")) {
      if (label.textContent.trim() !== "token") continue;
      const row = label.closest("div.mantine-Flex-root") || label.parentElement;
      const input = row ? row.querySelector("input") : null;
      if (input && input.type !== "password") {
        input.type = "password";
        input.autocomplete = "off";
      }
    }
  };
  mask();
  new MutationObserver(mask).observe(document.body, {
    childList: true,
    subtree: true,
    attributes: true,
    attributeFilter: ["type"],
  });
})();
