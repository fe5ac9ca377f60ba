// Checks that the built site's search works opened as files, with no network: Material's own
// bundle and search worker run in jsdom (Node; not a browser, and not part of `make test`,
// which has no Node), on file:// URLs, with the site's worker shim (file-worker.js).
//
//     make docs && npm install --prefix /tmp/jsd jsdom@26
//     NODE_PATH=/tmp/jsd/node_modules node docs/_gen/offline_search.js site/index.html predictor
//
// It opens the page, opens the search, types the query and prints the results' count and
// first links; it exits 1 when no result comes.
const { JSDOM, VirtualConsole } = require("jsdom");
const path = require("path");
const page = process.argv[2], query = process.argv[3] || "predictor";
const vc = new VirtualConsole();
vc.on("jsdomError", e => console.log("jsdomError:", e.message.slice(0, 200)));
vc.on("error", e => console.log("console.error:", String(e).slice(0, 200)));
vc.on("warn", e => console.log("console.warn:", String(e).slice(0, 200)));
const url = "file://" + path.resolve(page);
JSDOM.fromFile(path.resolve(page), {
  url, runScripts: "dangerously", resources: "usable", pretendToBeVisual: true, virtualConsole: vc,
  beforeParse(w) {
    w.matchMedia = q => ({ matches: false, media: q, addListener() {}, removeListener() {}, addEventListener() {}, removeEventListener() {} });
    w.ResizeObserver = class { observe() {} unobserve() {} disconnect() {} };
    w.IntersectionObserver = class { observe() {} unobserve() {} disconnect() {} };
    w.scrollTo = () => {};
    w.HTMLElement.prototype.scrollIntoView = () => {};
    w.__nativeWorker = typeof w.Worker;
  },
}).then(dom => {
  const w = dom.window;
  setTimeout(() => {
    console.log("Worker replaced:", w.Worker && w.Worker.name, "native before:", w.__nativeWorker);
    const input = w.document.querySelector("[data-md-component=search-query]");
    console.log("search input present:", !!input);
    const toggle = w.document.querySelector("#__search");
    toggle.checked = true; toggle.dispatchEvent(new w.Event("change", { bubbles: true }));
    input.dispatchEvent(new w.Event("focus"));
    input.value = query;
    input.dispatchEvent(new w.Event("input", { bubbles: true }));
    input.dispatchEvent(new w.KeyboardEvent("keyup", { bubbles: true, key: "r" }));
    setTimeout(() => {
      const meta = w.document.querySelector(".md-search-result__meta");
      const items = w.document.querySelectorAll(".md-search-result__item");
      console.log("meta:", meta && meta.textContent.trim());
      console.log("results:", items.length);
      for (const a of Array.from(w.document.querySelectorAll(".md-search-result__link")).slice(0, 5))
        console.log("  ", a.getAttribute("href"));
      process.exit(items.length ? 0 : 1);
    }, 4000);
  }, 3000);
});
