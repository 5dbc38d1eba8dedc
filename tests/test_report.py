"""contextflow-report over two real evaluations (the bundled LIBERO checkpoint served, its trials' objects moved;
the scripted expert, unmoved), opened in headless chromium over the DevTools protocol: no console error, nothing
fetched, every video plays, the plot has its bars, the page's counts are results.json's and the filter works."""

from __future__ import annotations

import importlib.util
import json
import shutil
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from conftest import unavailable
from contextflow.sim_clients import evaluate as eval_mod
from contextflow.sim_clients import report
from sim_fixtures import ServeProcess, needs_libero

ROOT = Path(__file__).resolve().parents[1]


def chromium() -> str:
    exe = next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome") if shutil.which(n)), None)
    if exe is None:
        unavailable("needs a headless chromium to open the report (Debian: apt-get install chromium; .ci/run does)")
    return exe


class DevTools:
    """A page of a headless chromium over the DevTools protocol: `.run(url, js)` loads the page, evaluates `js` (an
    expression whose promise gives a JSON string) and returns it parsed; the page's errors and requests are kept."""

    def __init__(self, ws) -> None:
        self.ws, self.next_id, self.events = ws, 0, []

    def call(self, method: str, timeout: float = 60, **params) -> dict:
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv(timeout))
            if msg.get("id") == self.next_id:
                assert "error" not in msg, msg
                return msg["result"]
            self.events.append(msg)

    def run(self, url: str, js: str) -> dict:
        for domain in ("Runtime", "Log", "Network", "Page"):
            self.call(f"{domain}.enable")
        self.call("Page.navigate", url=url)
        while not any(e.get("method") == "Page.loadEventFired" for e in self.events):
            self.events.append(json.loads(self.ws.recv(60)))
        got = self.call("Runtime.evaluate", timeout=120, expression=js, awaitPromise=True, returnByValue=True)
        assert "exceptionDetails" not in got, got
        return json.loads(got["result"]["value"])

    def errors(self) -> list[dict]:
        def is_error(e: dict) -> bool:
            p, m = e.get("params", {}), e.get("method")
            return (m == "Runtime.exceptionThrown" or (m == "Log.entryAdded" and p["entry"]["level"] == "error")
                    or (m == "Runtime.consoleAPICalled" and p["type"] in ("error", "assert")))
        return [e for e in self.events if is_error(e)]

    def requests(self) -> list[str]:
        return [e["params"]["request"]["url"] for e in self.events if e.get("method") == "Network.requestWillBeSent"]


@contextmanager
def headless_chromium(exe: str, profile: Path) -> Iterator[DevTools]:
    from websockets.sync.client import connect

    proc = subprocess.Popen([exe, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                             "--autoplay-policy=no-user-gesture-required", "--remote-debugging-port=0",
                             f"--user-data-dir={profile}", "about:blank"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        port_file, deadline = profile / "DevToolsActivePort", time.monotonic() + 60
        while not port_file.is_file() or not port_file.read_text().strip():
            assert time.monotonic() < deadline and proc.poll() is None, "chromium did not start"
            time.sleep(0.1)
        with urllib.request.urlopen(f"http://127.0.0.1:{port_file.read_text().split()[0]}/json/list", timeout=10) as r:
            page = next(t for t in json.load(r) if t["type"] == "page")
        with connect(page["webSocketDebuggerUrl"], max_size=None, open_timeout=30) as ws:
            yield DevTools(ws)
    finally:
        proc.terminate()
        proc.wait(20)


# Plays every video until its clock moves, reads the plot, the count cells and the trials each filter shows.
PAGE_CHECKS = """(async () => {
  const videos = await Promise.all([...document.querySelectorAll('video')].map(async v => {
    try { await v.play(); } catch (e) { return {error: String(e)}; }
    const t0 = performance.now();
    while (v.currentTime === 0 && performance.now() - t0 < 20000) await new Promise(r => setTimeout(r, 50));
    return {readyState: v.readyState, time: v.currentTime, height: v.videoHeight, error: v.error && v.error.code};
  }));
  const plot = document.getElementById('displacement-plot');
  const bars = [...document.querySelectorAll('#displacement-plot rect.bar')].map(r => ({
    successes: +r.dataset.successes, trials: +r.dataset.trials, width: r.getBBox().width}));
  const counts = [...document.querySelectorAll('td.count')].map(td => ({
    run: td.parentElement.dataset.run, task: td.parentElement.dataset.task || null, text: td.textContent}));
  const shown = {};
  for (const b of document.querySelectorAll('button[data-show]')) {
    b.click();
    shown[b.dataset.show] = [...document.querySelectorAll('figure.trial')].filter(f => !f.hidden && f.offsetParent)
      .map(f => f.dataset.outcome);
  }
  return JSON.stringify({videos, bars, counts, shown, plotWidth: plot ? plot.getBoundingClientRect().width : 0});
})()"""


def run_eval(out: Path, *args: str) -> dict:
    rc = eval_mod.main(["--video", str(out / "videos"), "--out", str(out), "--no-progress", *args])
    assert rc == 0
    return json.loads((out / "results.json").read_text())


@needs_libero
@pytest.mark.slow
@pytest.mark.timeout(600)
def test_report_of_a_real_eval_loads_plays_and_counts_in_a_browser(tmp_path):
    exe = chromium()
    if importlib.util.find_spec("gym_aloha") is None:
        unavailable("needs gym-aloha (the [sim] extra) for the expert's run")
    server = ServeProcess(["--ckpt", str(ROOT / "checkpoints/default")])
    try:  # the served checkpoint, 2 short trials with the tomato sauce moved 0-15 cm (a distance drawn per trial)
        moved = run_eval(tmp_path / "moved", "--server", server.url, "--sim", "libero", "--suite", "libero_object",
                         "--tasks", "tomato sauce", "--trials", "2", "--max-steps", "20",
                         "--move-target", "0:15", "--render-size", "128", "--fast-render")
    finally:
        server.close()
    # a success to filter for: ALOHA's scripted expert, one whole trial (~7 s; LIBERO's cannot: --policy expert
    # records with ALOHA's camera)
    expert = run_eval(tmp_path / "expert", "--policy", "expert", "--sim", "aloha", "--tasks", "transfer_cube",
                      "--trials", "1")
    page = tmp_path / "report.html"
    script = shutil.which("contextflow-report", path=str(Path(sys.executable).parent))
    command = [script] if script else [sys.executable, "-m", "contextflow.sim_clients.report"]
    done = subprocess.run([*command, str(tmp_path / "moved"), str(tmp_path / "expert"), "--out", str(page)],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr

    with headless_chromium(exe, tmp_path / "profile") as browser:
        seen = browser.run(page.as_uri(), PAGE_CHECKS)
        errors, requests = browser.errors(), browser.requests()
    assert errors == []
    assert all(u == page.as_uri() or u.startswith("data:") for u in requests), requests  # nothing fetched
    runs = {"moved": moved, "expert": expert}  # named by their folders below the one they share
    episodes = [e for r in runs.values() for t in r["tasks"] for e in t["episodes"]]
    assert len(seen["videos"]) == len(episodes) == 3  # every trial's video, each playing, the demo beside it
    assert all(v.get("readyState", 0) >= 2 and v["time"] > 0 and v["height"] >= 256 for v in seen["videos"]), seen
    assert seen["plotWidth"] > 0 and all(b["width"] > 0 for b in seen["bars"])
    distances = {round(max([m["distance_cm"] for m in (e.get("moved") or {}).values()] or [0]), 1) for e in episodes}
    assert len(seen["bars"]) == len(distances) and sum(b["trials"] for b in seen["bars"]) == len(episodes)
    assert sum(b["successes"] for b in seen["bars"]) == sum(e["success"] for e in episodes)
    expected = [{"run": name, "task": t["id"], "text": f"{t['successes']}/{t['trials']}"}
                for name, r in runs.items() for t in r["tasks"]]
    pooled = [{"run": name, "task": None, "text": f"{r['successes']}/{r['total_trials']}"} for name, r in runs.items()]
    wins = sum(r["successes"] for r in runs.values())
    total = {"run": "all", "task": None, "text": f"{wins}/{sum(r['total_trials'] for r in runs.values())}"}
    assert sorted(seen["counts"], key=str) == sorted(expected + pooled + [total], key=str)
    outcomes = ["success" if e["success"] else "failure" for e in episodes]
    assert sorted(seen["shown"]["all"]) == sorted(outcomes)
    assert seen["shown"]["success"] == ["success"] * wins and seen["shown"]["failure"] == ["failure"] * (3 - wins)


def test_few_distances_get_a_bar_each_and_many_are_binned_by_5_cm():
    def trials(distances):
        return [report.Trial("run", "0", k, k % 2 == 0, 10, d, "", None) for k, d in enumerate(distances)]

    assert report.displacement_bars(trials([0, 10, 10, 15])) == [("0 cm", 1, 1), ("10 cm", 1, 2), ("15 cm", 0, 1)]
    bars = report.displacement_bars(trials([0, 0.5, 1, 2, 3, 4, 6, 7, 12]))
    assert bars == [("0 cm", 1, 1), ("0-5 cm", 2, 5), ("5-10 cm", 1, 2), ("10-15 cm", 1, 1)]


def test_a_folder_without_results_is_refused_naming_it(tmp_path, capsys):
    assert report.main([str(tmp_path), "--out", str(tmp_path / "r.html")]) == 2
    assert f"{tmp_path}: no results.json" in capsys.readouterr().err and not (tmp_path / "r.html").exists()
