"""Which frames a real browser displayed, and when: read from the pictures themselves.

Every display JPEG names its frame and its overlay's frame in a comment (console.gui.frame_view.FRAME_COMMENT).
The script below, evaluated in the console's page, reads that comment from each JPEG blob the page makes an
object URL of, and notes the time the page's <img> finished loading that URL: a picture replaced before it
loaded was never displayed and is not counted. It needs no animation-frame polling, which would itself keep
the page drawing 60 frames a second and take CPU from what it measures.

`window.__sf` collects [wall-clock ms, live frame id, overlay frame id or null] per displayed picture.
"""

from __future__ import annotations

from console.gui.frame_view import FRAME_COMMENT

_COMMENT_PATTERN = FRAME_COMMENT.format(frame=r"(\d+)", overlay=r"(-?\d+)")  # the JPEG comment, as a JS regex

DISPLAYED_FRAMES_JS = r"""
() => {
  window.__sf = [];
  const ids = new Map(), loaded = new Map();  // blob URL -> [live, overlay]; blob URL -> load time (ms)
  const note = (url, t, id) => { window.__sf.push([t, id[0], id[1] < 0 ? null : id[1]]); ids.delete(url); loaded.delete(url); };
  const create = URL.createObjectURL.bind(URL);
  URL.createObjectURL = (obj) => {
    const url = create(obj);
    if (obj instanceof Blob && obj.type === 'image/jpeg') {
      obj.slice(0, 128).arrayBuffer().then((buf) => {
        const m = /COMMENT_PATTERN/.exec(String.fromCharCode(...new Uint8Array(buf)));
        if (!m) return;
        const id = [Number(m[1]), Number(m[2])];
        if (loaded.has(url)) note(url, loaded.get(url), id); else ids.set(url, id);
        if (ids.size > 256) ids.delete(ids.keys().next().value);  // replaced before they loaded
      });
    }
    return url;
  };
  document.addEventListener('load', (event) => {
    const img = event.target;
    if (!(img instanceof HTMLImageElement) || !img.src.startsWith('blob:')) return;
    const t = Date.now();
    if (ids.has(img.src)) note(img.src, t, ids.get(img.src)); else loaded.set(img.src, t);
    if (loaded.size > 256) loaded.delete(loaded.keys().next().value);
  }, true);
}
""".replace("COMMENT_PATTERN", _COMMENT_PATTERN)
