// Search on a site opened as files (site/index.html, file://).
//
// Material for MkDocs runs its search in a Web Worker, and browsers refuse to start a worker
// from a file:// page. Material's offline plugin points the pages at a shim on unpkg.com,
// which a reader without a network cannot load; docs/_gen/hooks.py points them here instead.
// This stand-in runs the worker's script in a hidden iframe of the page's own origin: the
// script's global addEventListener("message") and postMessage become events passed between
// the page and the frame. It does nothing when the site is served over http(s).
(function () {
  "use strict";
  if (location.protocol !== "file:") return;

  function load(scope, src) {
    return new Promise(function (resolve, reject) {
      var doc = scope.document;
      var script = doc.createElement("script");
      script.src = src;
      script.onload = function () { resolve(); };
      script.onerror = function () { reject(new Error("cannot load " + src)); };
      (doc.head || doc.documentElement).appendChild(script);
    });
  }

  class FileWorker extends EventTarget {
    constructor(url) {
      super();
      this.onmessage = null;
      this.onerror = null;
      this._pending = [];
      this._started = false;
      var frame = document.createElement("iframe");
      frame.setAttribute("aria-hidden", "true");
      frame.tabIndex = -1;
      frame.style.display = "none";
      (document.body || document.documentElement).appendChild(frame);
      this._frame = frame;
      var scope = frame.contentWindow;
      var self = this;
      // what the worker's script calls as globals
      scope.postMessage = function (data) { self._emit("message", data); };
      scope.importScripts = function () {
        var urls = Array.prototype.slice.call(arguments);
        return urls.reduce(function (done, u) {
          return done.then(function () { return load(scope, new URL(u, location.href).href); });
        }, Promise.resolve());
      };
      load(scope, new URL(url, location.href).href).then(
        function () {
          self._started = true;
          self._pending.forEach(function (data) { self._deliver(data); });
          self._pending = [];
        },
        function (error) { self._emit("error", error); }
      );
    }

    postMessage(data) {
      if (this._started) this._deliver(data);
      else this._pending.push(data);
    }

    terminate() {
      this._frame.remove();
    }

    _deliver(data) {
      var scope = this._frame.contentWindow;
      setTimeout(function () {
        scope.dispatchEvent(new scope.MessageEvent("message", { data: data }));
      }, 0);
    }

    _emit(type, data) {
      var event = type === "message"
        ? new MessageEvent("message", { data: data })
        : new ErrorEvent("error", { error: data, message: String(data) });
      this.dispatchEvent(event);
      var handler = this["on" + type];
      if (typeof handler === "function") handler.call(this, event);
    }
  }

  window.Worker = FileWorker;
})();
