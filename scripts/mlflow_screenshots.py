#!/usr/bin/env python
"""Screenshots of the MLflow UI in headless Chromium (the README's docs/img/ pictures).

Drives Chromium over the DevTools protocol (aiohttp comes with MLflow): opens each page in a
fresh profile, as a new user would, optionally clicks elements (expand a parent run, close the
assistant panel), then saves a PNG.

    make ui PORT=5055 &
    .venv/bin/python scripts/mlflow_screenshots.py --port 5055 \\
        'runs.png=#/experiments/1/runs?workflowType=machine_learning' --click expand

``--click expand`` is :data:`EXPAND`, which expands every parent run of the runs table (in
MLflow 3.18 the expander is the one, unlabelled, button of a parent's Run Name cell). The
compare view of some runs is ``'compare.png=#/compare-runs?runs=["ID1","ID2"]&experiments=["1"]'``.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import json
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import aiohttp

CLOSE_ASSISTANT = "button[aria-label='Close'], button[aria-label='Close assistant']"
#: Expands every parent run in the runs table (MLflow 3.18: the unlabelled button of its Run Name cell).
EXPAND = '.ag-cell[col-id*="Run Name"] button'
#: Names ``--click`` takes for a selector.
SELECTORS = {"expand": EXPAND}


async def _widen_run_names(call, pixels: int) -> None:
    """Drag the right edge of the runs table's Run Name column ``pixels`` to the right, as a
    user does once (190 px by default: some 14 characters of a child run's name show)."""
    # The handle straddles the next header, which is on top of its right half: press where
    # the handle itself is hit.
    js = (
        "(() => { const h = document.querySelector('.ag-header-cell[col-id*=\"Run Name\"] .ag-header-cell-resize');"
        " const r = h.getBoundingClientRect(); const y = r.y + r.height / 2;"
        " for (let x = r.x; x < r.right; x++) { if (document.elementFromPoint(x, y) === h) return [x, y]; }"
        " return [r.x, y]; })()"
    )
    x, y = (await call("Runtime.evaluate", expression=js, returnByValue=True))["result"]["value"]
    await call("Input.dispatchMouseEvent", type="mousePressed", x=x, y=y, button="left", clickCount=1)
    for step in range(1, 11):
        await call("Input.dispatchMouseEvent", type="mouseMoved", x=x + pixels * step / 10, y=y, button="left")
    await call("Input.dispatchMouseEvent", type="mouseReleased", x=x + pixels, y=y, button="left", clickCount=1)
    await call("Input.dispatchMouseEvent", type="mouseMoved", x=1, y=1)  # no header tooltip in the shot
    await asyncio.sleep(1)


async def _shoot(ws_url: str, url: str, out: Path, clicks: list[str], settle: float, widen: int = 0) -> None:
    async with aiohttp.ClientSession() as session, session.ws_connect(ws_url, max_msg_size=0) as ws:
        ids = iter(range(1, 10_000))

        async def call(method: str, **params):
            msg_id = next(ids)
            await ws.send_str(json.dumps({"id": msg_id, "method": method, "params": params}))
            async for msg in ws:
                data = json.loads(msg.data)
                if data.get("id") == msg_id:
                    return data.get("result", {})
            raise RuntimeError("DevTools connection closed")

        await call("Page.enable")
        await call("Page.navigate", url=url)
        await asyncio.sleep(settle)
        if widen:
            await _widen_run_names(call, widen)
        for selector in clicks:
            selector = SELECTORS.get(selector, selector)
            if selector.startswith("text="):  # the innermost element showing exactly this text
                js = (
                    "Array.from(document.querySelectorAll('*')).filter(e => e.children.length === 0 && "
                    f"e.textContent.trim() === {json.dumps(selector[5:])}).forEach(e => e.click())"
                )
            else:
                js = f"Array.from(document.querySelectorAll({json.dumps(selector)})).forEach(e => e.click())"
            await call("Runtime.evaluate", expression=js)
            await asyncio.sleep(2)
        shot = await call("Page.captureScreenshot", format="png")
        out.write_bytes(base64.b64decode(shot["data"]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("pages", nargs="+", help="OUT.png=#/route (a page of the UI)")
    parser.add_argument("--port", type=int, default=5055, help="the running `mlflow ui`")
    parser.add_argument(
        "--click",
        action="append",
        default=[],
        help="CSS selector, text=LABEL or 'expand' (every parent run) to click before the shot, in order",
    )
    parser.add_argument("--size", default="1600,900")
    parser.add_argument(
        "--widen-names", type=int, default=0, metavar="PX", help="drag the Run Name column PX wider first"
    )
    parser.add_argument("--settle", type=float, default=12.0, help="seconds for the page to load")
    args = parser.parse_args()
    chromium = shutil.which("chromium") or shutil.which("chromium-browser") or "chromium"
    for page in args.pages:
        out, _, route = page.partition("=")
        with tempfile.TemporaryDirectory() as profile:
            proc = subprocess.Popen(
                [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                 f"--user-data-dir={profile}", f"--window-size={args.size}", "--remote-debugging-port=9333",
                 "about:blank"],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )  # fmt: skip
            try:
                ws_url = asyncio.run(_target(9333))
                url = f"http://127.0.0.1:{args.port}/{route}"
                asyncio.run(
                    _shoot(ws_url, url, Path(out), [*args.click, CLOSE_ASSISTANT], args.settle, args.widen_names)
                )
                print(f"{out}: {url}")
            finally:
                proc.terminate()
                proc.wait(timeout=30)


async def _target(port: int) -> str:
    """The DevTools websocket of Chromium's first page (retried while it starts)."""
    deadline = time.time() + 60
    async with aiohttp.ClientSession() as session:
        while True:
            try:
                async with session.get(f"http://127.0.0.1:{port}/json") as resp:
                    pages = [t for t in await resp.json() if t.get("type") == "page"]
                    if pages:
                        return pages[0]["webSocketDebuggerUrl"]
            except aiohttp.ClientError:
                if time.time() > deadline:
                    raise
            await asyncio.sleep(0.5)


if __name__ == "__main__":
    main()
