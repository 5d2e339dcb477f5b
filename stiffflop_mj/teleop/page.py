"""The console page of ``stiffflop teleop --input web`` (served by ``stiffflop_mj.teleop.web``).

Keys and buttons become commands with sequence numbers, sent one at a time in order and resent until
acknowledged; the status line is polled, and the scene's JPEG loaded when the status names a new frame.
"""

__all__ = ["CONSOLE_PAGE", "KEY_ACTIONS"]

# KeyboardEvent.key -> action (the desktop viewer's bindings)
KEY_ACTIONS = {
    "ArrowRight": "+x", "ArrowLeft": "-x", "ArrowUp": "+y", "ArrowDown": "-y", "PageUp": "+z", "PageDown": "-z",
    "Insert": "mark", "Delete": "unmark", "Home": "home", "End": "quit",
}  # fmt: skip

_KEYS_JS = "{" + ", ".join(f'"{k}": "{a}"' for k, a in KEY_ACTIONS.items()) + "}"

CONSOLE_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>STIFF-FLOP surgeon's console</title>
<style>
 body { margin: 0; background: #1e2126; color: #e8e8e8; font: 14px system-ui, sans-serif; }
 main { display: flex; gap: 16px; padding: 12px; }
 #scene { width: 640px; height: 480px; background: #000; border-radius: 4px; }
 #panel { display: flex; flex-direction: column; gap: 8px; min-width: 260px; }
 .row { display: flex; gap: 6px; }
 button { flex: 1; padding: 8px 0; font: 15px monospace; background: #39404a; color: #fff;
          border: 1px solid #555; border-radius: 4px; cursor: pointer; }
 button:active { background: #5a6675; }
 #status { font: 13px monospace; padding: 8px 12px; background: #111; white-space: pre-wrap; }
 kbd { background: #333; padding: 0 4px; border-radius: 3px; }
 small { color: #aaa; }
</style></head>
<body>
<div id="status">starting</div>
<main>
 <img id="scene" alt="the surgical scene">
 <div id="panel">
  <div class="row"><button data-action="-x">-x</button><button data-action="+x">+x</button></div>
  <div class="row"><button data-action="-y">-y</button><button data-action="+y">+y</button></div>
  <div class="row"><button data-action="-z">-z</button><button data-action="+z">+z</button></div>
  <div class="row"><button data-action="mark">mark</button><button data-action="unmark">unmark</button></div>
  <div class="row"><button data-action="home">home</button><button data-action="quit">quit</button></div>
  <div id="queue"><small>commands sent 0, acknowledged 0</small></div>
  <small><kbd>&larr;</kbd><kbd>&rarr;</kbd> x, <kbd>&uarr;</kbd><kbd>&darr;</kbd> y, <kbd>PgUp</kbd><kbd>PgDn</kbd> z,
   <kbd>Insert</kbd> mark the tip as a via-point, <kbd>Delete</kbd> drop the last one, <kbd>Home</kbd> back to
   the start, <kbd>End</kbd> end the session (so does closing this page).</small>
 </div>
</main>
<script>
const KEYS = __KEYS__;
const pending = []; let seq = 0, acked = 0, sending = false;
const sleep = ms => new Promise(r => setTimeout(r, ms));
function showQueue() {
  document.getElementById("queue").innerHTML = `<small>commands sent ${seq}, acknowledged ${acked}</small>`;
}
function send(action) { seq += 1; pending.push({seq: seq, action: action}); showQueue(); pump(); }
async function pump() {
  if (sending) return; sending = true;
  while (pending.length) {
    const c = pending[0];
    try {
      const r = await fetch("/command", {method: "POST", headers: {"Content-Type": "application/json"},
                                         body: JSON.stringify(c)});
      if (r.ok) { pending.shift(); acked = c.seq; showQueue(); }
      else await sleep(200);
    } catch (e) { await sleep(200); }
  }
  sending = false;
}
document.addEventListener("keydown", e => {
  const a = KEYS[e.key];
  if (a) { e.preventDefault(); send(a); }
});
for (const b of document.querySelectorAll("button[data-action]"))
  b.addEventListener("click", () => send(b.dataset.action));
async function poll() {
  while (true) {
    try {
      const s = await (await fetch("/status")).json();
      document.getElementById("status").textContent = s.line;
      document.getElementById("status").dataset.applied = s.applied;
      if (s.frame !== frame) { frame = s.frame; img.src = "/frame.jpg?n=" + frame; }
    } catch (e) { document.getElementById("status").textContent = "session ended"; return; }
    await sleep(250);
  }
}
const img = document.getElementById("scene");
let frame = -1;
window.addEventListener("pagehide", () => navigator.sendBeacon("/closed", ""));
poll();
</script>
</body></html>
""".replace("__KEYS__", _KEYS_JS)
