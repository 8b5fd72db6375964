"""Live frames reach a real Chromium at the source's rate while the model is slow: the real MuJoCo simulator
(20 frames/s), a stand-in shape model that takes 300 ms a frame (tests/console/slow_standins.py), real viser.
The page's frame counter advances with the live frames, the overlay with the model, and the overlay's age
is on the page."""

from __future__ import annotations

import pytest
from chromium_page import chromium_missing, chromium_page

if chromium_missing():
    pytest.skip(chromium_missing(), allow_module_level=True)

from console_standins import TOY_FACTORIES, wait_for  # noqa: E402
from slow_standins import SLOW_MODEL_S, make_slow_predictor  # noqa: E402

from console.app import ConsoleApp, ConsoleConfig  # noqa: E402
from console.ports import free_local_port  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore:Queued a GuiUpdateMessage on a closed connection")

# Every change of the page's frame line, read on each animation frame: [ms, live frame, overlay frame, age ms].
WATCH_JS = """
() => {
  window.__live = [];
  let last = null;
  const tick = () => {
    const el = document.querySelector('#sf-frame');
    if (el && el.dataset.frame + '/' + el.dataset.overlayFrame !== last) {
      last = el.dataset.frame + '/' + el.dataset.overlayFrame;
      window.__live.push([performance.now(), Number(el.dataset.frame), el.dataset.overlayFrame,
                          el.dataset.overlayAgeMs, el.textContent]);
    }
    requestAnimationFrame(tick);
  };
  requestAnimationFrame(tick);
}
"""


@pytest.fixture(scope="module")
def slow_console(tmp_path_factory):
    factories = {"predictor": make_slow_predictor, "policy": TOY_FACTORIES["policy"]}
    app = ConsoleApp(ConsoleConfig(http_port=free_local_port(), runs_dir=tmp_path_factory.mktemp("runs"),
                                   record=False, control_factories=factories))
    app.start()
    assert app.wait_ready(timeout_s=180), "the console never processed a frame"
    yield app
    app.close()


def test_live_frames_reach_the_page_at_the_source_rate_while_the_model_is_slow(slow_console):
    with chromium_page(f"http://127.0.0.1:{slow_console.port}") as page:
        page.locator("#sf-frame").first.wait_for(timeout=60000)
        wait_for(lambda: page.locator("#sf-frame").first.get_attribute("data-overlay-frame"), 20,
                 "a first overlay on the page")
        page.evaluate(WATCH_JS)
        page.wait_for_timeout(4000)
        seen = page.evaluate("() => window.__live")
    live_frames = {fid for _, fid, _, _, _ in seen}
    print(f"in 4 s: {len({f for _, f, *_ in seen})} live frames, {len({o for _, _, o, *_ in seen if o})} overlays")
    overlays = {ofid for _, _, ofid, _, _ in seen if ofid}
    # 4 s of a 300 ms model: at most ~14 overlays; the simulator's 20 frames/s give several times as many frames.
    assert len(overlays) >= 2, seen
    assert len(overlays) <= 4.0 / SLOW_MODEL_S + 2
    assert len(live_frames) >= 2 * len(overlays), (len(live_frames), len(overlays))
    ages = [float(age) for _, _, _, age, _ in seen if age]
    assert max(ages) >= 100.0, ages  # shown on newer frames, with the age on the page
    assert any("ms old" in text for *_, text in seen)
    snapshot = slow_console.status_snapshot()
    assert snapshot["live_frames_shown"] > snapshot["overlays_shown"] > 0
