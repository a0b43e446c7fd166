"""A read-only local web page of the running estimate (tornado).

:class:`Dashboard` serves, on ``127.0.0.1`` unless told otherwise, two GET resources: ``/`` (one
self-contained page: no script, style or font from elsewhere) and ``/state.json`` (the latest
snapshot).  The page polls the snapshot four times a second and shows a heading dial (true
heading, magnetic beside it), σ, health and its reason, the delay/lag state when the engine has
one, the window's NIS and gated share, the heading-out counters, and the twelve Poisson
coefficients over time with their ±2σ bands.  Nothing on it can change the estimate or the
autopilot: other methods are refused (405).

The server runs its own asyncio loop in a daemon thread; :meth:`Dashboard.update` is called from
the live loop and only swaps the snapshot under a lock.
"""

from __future__ import annotations

import asyncio
import json
import math
import threading
from typing import Any

from ..estimation.layout import HEADING, INDUCED, PERMANENT
from ..estimation.output import COEFF_COLUMNS

__all__ = ["Dashboard", "snapshot"]

_COEFF_UNITS = ("",) * 9 + (" nT",) * 3


def snapshot(upd: Any, sink: Any = None) -> dict[str, Any]:
    """JSON-ready snapshot of a :class:`~.loop.LiveUpdate` (and the sink's counters)."""
    x, s = upd.x, upd.sigma
    lay = upd.layout
    coef = [float(v) for v in list(x[INDUCED]) + list(x[PERMANENT])]
    coef_s = [float(v) for v in list(s[INDUCED]) + list(s[PERMANENT])]
    delay = None
    if lay.lag:
        delay = {"name": "lag_s", "value": float(x[lay.lag_index]),
                 "sigma": float(s[lay.lag_index])}

    def fin(v: float) -> float | None:
        return float(v) if math.isfinite(v) else None

    return {
        "row": int(upd.index), "time_s": float(upd.time_s),
        "heading_deg": math.degrees(upd.heading_true_rad),
        "heading_mag_deg": math.degrees(upd.heading_mag_rad),
        "heading_sigma_deg": math.degrees(float(s[HEADING])),
        "declination_deg": math.degrees(upd.declination_rad),
        "health_ok": bool(upd.health.ok), "health": upd.health.reason,
        "nis_window": fin(upd.health.nis_window), "gated_share": float(upd.health.gated_share),
        "warmup": bool(upd.warmup), "delay": delay,
        "coefficients": dict(zip(COEFF_COLUMNS, coef, strict=True)),
        "coefficient_sigmas": dict(zip(COEFF_COLUMNS, coef_s, strict=True)),
        "sink": None if sink is None else {**sink.counts, "blocked": sink.blocked_reason},
    }


_PAGE = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>magheading live</title>
<style>
body{font-family:sans-serif;margin:16px;background:#f7f7f5;color:#222}
.top{display:flex;gap:24px;align-items:flex-start;flex-wrap:wrap}
table{border-collapse:collapse}td{padding:2px 10px 2px 0}
.ok{color:#176d1b;font-weight:bold}.bad{color:#a31515;font-weight:bold}
#coef{display:grid;grid-template-columns:repeat(4,230px);gap:8px;margin-top:16px}
canvas{background:#fff;border:1px solid #ccc}
</style></head><body>
<h2>magheading live</h2>
<div class="top">
<svg id="dial" width="240" height="240" viewBox="-120 -120 240 240">
<circle r="110" fill="#fff" stroke="#333" stroke-width="2"/>
<g id="ticks"></g>
<text x="0" y="-88" text-anchor="middle" font-size="16">N</text>
<text x="92" y="6" text-anchor="middle" font-size="16">E</text>
<text x="0" y="100" text-anchor="middle" font-size="16">S</text>
<text x="-92" y="6" text-anchor="middle" font-size="16">W</text>
<g id="needle"><polygon points="0,-80 7,0 -7,0" fill="#b22"/>
<polygon points="0,60 7,0 -7,0" fill="#555"/></g>
<circle r="5" fill="#222"/></svg>
<table>
<tr><td>true heading</td><td><span id="heading">–</span> deg</td></tr>
<tr><td>magnetic heading</td><td><span id="heading_mag">–</span> deg</td></tr>
<tr><td>σ heading</td><td><span id="sigma">–</span> deg</td></tr>
<tr><td>declination</td><td><span id="declination">–</span> deg</td></tr>
<tr><td>health</td><td><span id="health">–</span></td></tr>
<tr><td>delay / lag</td><td><span id="delay">–</span></td></tr>
<tr><td>NIS (window)</td><td><span id="nis">–</span></td></tr>
<tr><td>gated share</td><td><span id="gated">–</span></td></tr>
<tr><td>row / time</td><td><span id="row">–</span></td></tr>
<tr><td>heading out</td><td><span id="sink">–</span></td></tr>
<tr><td>refreshes</td><td><span id="refreshes">0</span></td></tr>
</table></div>
<div id="coef"></div>
<script>
"use strict";
var names=__NAMES__, units=__UNITS__, hist={t:[]}, refreshes=0;
var ticks=document.getElementById("ticks");
for(var a=0;a<360;a+=30){var l=document.createElementNS("http://www.w3.org/2000/svg","line");
l.setAttribute("x1",0);l.setAttribute("y1",-110);l.setAttribute("x2",0);l.setAttribute("y2",-98);
l.setAttribute("stroke","#333");l.setAttribute("transform","rotate("+a+")");ticks.appendChild(l);}
var box=document.getElementById("coef");
names.forEach(function(n){hist[n]=[];hist[n+"_s"]=[];var c=document.createElement("canvas");
c.width=230;c.height=110;c.id="plot-"+n;box.appendChild(c);});
function txt(id,v){document.getElementById(id).textContent=v;}
function plot(n,u){var c=document.getElementById("plot-"+n),g=c.getContext("2d");
g.clearRect(0,0,c.width,c.height);var v=hist[n],s=hist[n+"_s"],t=hist.t;if(v.length<1)return;
var lo=Infinity,hi=-Infinity;for(var i=0;i<v.length;i++){lo=Math.min(lo,v[i]-2*s[i]);
hi=Math.max(hi,v[i]+2*s[i]);}if(!(hi>lo)){hi=lo+1;}
var t0=t[0],t1=Math.max(t[t.length-1],t0+1);
function X(x){return 4+(x-t0)/(t1-t0)*(c.width-8);}function Y(y){return 18+(hi-y)/(hi-lo)*(c.height-24);}
g.fillStyle="rgba(70,110,200,0.25)";g.beginPath();
for(i=0;i<v.length;i++){g.lineTo(X(t[i]),Y(v[i]+2*s[i]));}
for(i=v.length-1;i>=0;i--){g.lineTo(X(t[i]),Y(v[i]-2*s[i]));}g.fill();
g.strokeStyle="#1a3d8f";g.beginPath();for(i=0;i<v.length;i++){g.lineTo(X(t[i]),Y(v[i]));}g.stroke();
g.fillStyle="#222";g.font="12px sans-serif";
g.fillText(n+" = "+v[v.length-1].toPrecision(5)+u+"  ±2σ "+(2*s[s.length-1]).toPrecision(2),4,13);}
function show(d){refreshes++;txt("refreshes",refreshes);if(d.row===undefined){return;}
document.getElementById("needle").setAttribute("transform","rotate("+d.heading_deg.toFixed(3)+")");
txt("heading",d.heading_deg.toFixed(2));txt("heading_mag",d.heading_mag_deg.toFixed(2));
txt("sigma",d.heading_sigma_deg.toFixed(3));txt("declination",d.declination_deg.toFixed(3));
var h=document.getElementById("health");h.textContent=d.health_ok?"ok":d.health;
h.className=d.health_ok?"ok":"bad";
txt("delay",d.delay?(d.delay.value.toFixed(3)+" ± "+d.delay.sigma.toFixed(3)+" s"):"no delay state in the engine");
txt("nis",d.nis_window===null?"–":d.nis_window.toFixed(2));
txt("gated",(100*d.gated_share).toFixed(1)+" %");
txt("row",d.row+" / "+d.time_s.toFixed(1)+" s"+(d.warmup?" (start window)":""));
txt("sink",d.sink?(d.sink.blocked?("closed: "+d.sink.blocked):(d.sink.sent+" sent")):"no route");
if(!hist.t.length||d.time_s>hist.t[hist.t.length-1]){hist.t.push(d.time_s);
names.forEach(function(n){hist[n].push(d.coefficients[n]);hist[n+"_s"].push(d.coefficient_sigmas[n]);});
if(hist.t.length>600){hist.t.shift();names.forEach(function(n){hist[n].shift();hist[n+"_s"].shift();});}}
names.forEach(function(n,i){plot(n,units[i]);});}
function poll(){fetch("state.json",{cache:"no-store"}).then(function(r){return r.json();})
.then(show).catch(function(){});}
poll();setInterval(poll,250);
</script></body></html>
"""


def page_html() -> str:
    """The dashboard page."""
    return (_PAGE.replace("__NAMES__", json.dumps(list(COEFF_COLUMNS)))
            .replace("__UNITS__", json.dumps(list(_COEFF_UNITS))))


__all__.append("page_html")


class Dashboard:
    """The dashboard server (see the module docstring).

    Parameters
    ----------
    port : int
        TCP port (0: any free port; :attr:`port` tells which).
    host : str
        Address to bind, ``127.0.0.1`` by default (binding elsewhere exposes the page).
    """

    def __init__(self, port: int = 0, host: str = "127.0.0.1") -> None:
        self.host = host
        self.port = int(port)
        self._lock = threading.Lock()
        self._snap: dict[str, Any] = {}
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    def update(self, upd: Any, sink: Any = None) -> None:
        """New snapshot from a live update."""
        snap = snapshot(upd, sink)
        with self._lock:
            self._snap = snap

    def current(self) -> dict[str, Any]:
        with self._lock:
            return dict(self._snap)

    def start(self) -> None:
        """Bind and serve in a daemon thread (returns once listening)."""
        self._thread = threading.Thread(target=self._serve, name="magheading-dashboard",
                                        daemon=True)
        self._thread.start()
        self._ready.wait(10.0)
        if self._error is not None:
            raise OSError(f"dashboard on {self.host}:{self.port}: {self._error}")

    def _serve(self) -> None:
        import tornado.httpserver
        import tornado.netutil
        import tornado.web

        dash = self
        page = page_html().encode()

        class Page(tornado.web.RequestHandler):
            def get(self) -> None:
                self.set_header("Content-Type", "text/html; charset=utf-8")
                self.set_header("Cache-Control", "no-store")
                self.write(page)

        class State(tornado.web.RequestHandler):
            def get(self) -> None:
                self.set_header("Content-Type", "application/json")
                self.set_header("Cache-Control", "no-store")
                self.write(json.dumps(dash.current()))

        loop = asyncio.new_event_loop()
        asyncio.set_event_loop(loop)
        self._loop = loop
        try:
            socks = tornado.netutil.bind_sockets(self.port, self.host)
            self.port = socks[0].getsockname()[1]
            app = tornado.web.Application([(r"/", Page), (r"/state\.json", State)])
            server = tornado.httpserver.HTTPServer(app)
            server.add_sockets(socks)
        except Exception as exc:  # bind errors surface in start()
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        try:
            loop.run_forever()
        finally:
            server.stop()
            loop.close()

    def stop(self) -> None:
        """Stop serving."""
        if self._loop is not None and self._loop.is_running():
            self._loop.call_soon_threadsafe(self._loop.stop)
        if self._thread is not None:
            self._thread.join(5.0)
