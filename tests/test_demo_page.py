"""The demo page at `/` in real headless Chromium (Debian's /usr/bin/chromium, driven by
Playwright) against a real service process: load a real video, draw the box with the mouse,
stream over the WebSocket, and check that the boxes come back and follow the person, compared
with core.Tracker run on the same frames. A screenshot is kept under test-artifacts/."""

from __future__ import annotations

import math
import statistics
from pathlib import Path

import pytest

from helpers.data import VIDEOS_DIR

REPO = Path(__file__).resolve().parents[1]
VIDEO = VIDEOS_DIR / "oneperson.mp4"
ARTIFACTS = REPO / "test-artifacts"
CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--no-first-run",
    "--disable-sync",
]

# The person walking in oneperson.mp4, first frame, video pixels (checked by eye on frame 0).
FIRST_BOX = (198.0, 110.0, 72.0, 178.0)
TRACK_SECONDS = 6.0  # of video; the person walks ~150 px to the right in that time
PLAYBACK_RATE = "0.5"  # half speed, so a shared 2-core CI machine still tracks many frames
STATES = {"initialized", "tracking", "uncertain", "lost"}

sync_api = pytest.importorskip("playwright.sync_api", reason="playwright (dev extra) not installed")
if not CHROMIUM.exists():
    pytest.skip(
        "Debian chromium missing at /usr/bin/chromium (run scripts/ensure-browser.sh)",
        allow_module_level=True,
    )
if not VIDEO.is_file():
    pytest.skip(f"shared video not found at {VIDEO} (clone shared/ beside the repo)", allow_module_level=True)


def decoded_frames(path: Path, seconds: float):
    """(timestamps in ms, BGR frames) of the video's first `seconds`, as OpenCV decodes them."""
    import cv2

    capture = cv2.VideoCapture(str(path))
    stamps, frames = [], []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        stamp = capture.get(cv2.CAP_PROP_POS_MSEC)
        if stamp > seconds * 1000 + 500:
            break
        stamps.append(stamp)
        frames.append(frame)
    capture.release()
    return stamps, frames


def transcode_to_webm(source: Path, target: Path, seconds: float) -> Path:
    """A few seconds of `source` as VP8 WebM, for a Chromium build without that codec."""
    import cv2

    capture = cv2.VideoCapture(str(source))
    fps = capture.get(cv2.CAP_PROP_FPS) or 25.0
    size = (int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)), int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)))
    writer = cv2.VideoWriter(str(target), cv2.VideoWriter_fourcc(*"VP80"), fps, size)
    for _ in range(int(fps * (seconds + 1))):
        ok, frame = capture.read()
        if not ok:
            break
        writer.write(frame)
    writer.release()
    capture.release()
    return target


def reference_track(frames) -> list[tuple[float, float, float, float]]:
    """core.Tracker with the service's default config on every frame."""
    from core import Tracker, TrackerConfig

    tracker = Tracker(TrackerConfig())
    boxes = [tuple(tracker.init(frames[0], FIRST_BOX).box)]
    boxes += [tuple(tracker.update(frame).box) for frame in frames[1:]]
    return boxes


def centre(box) -> tuple[float, float]:
    return box[0] + box[2] / 2, box[1] + box[3] / 2


def frame_at(stamps: list[float], ts_ms: float) -> int:
    """Index of the frame shown at media time ts_ms (the last one that started by then)."""
    index = 0
    for i, stamp in enumerate(stamps):
        if stamp <= ts_ms + 1.0:
            index = i
    return index


def draw_box(page, box) -> None:
    """Drag from the box's top-left to its bottom-right corner over the canvas, like a user."""
    rect = page.eval_on_selector(
        "#view",
        "c => { const r = c.getBoundingClientRect(); "
        "return {x: r.x, y: r.y, w: r.width, h: r.height, cw: c.width, ch: c.height}; }",
    )
    sx, sy = rect["w"] / rect["cw"], rect["h"] / rect["ch"]
    x0, y0 = rect["x"] + box[0] * sx, rect["y"] + box[1] * sy
    x1, y1 = rect["x"] + (box[0] + box[2]) * sx, rect["y"] + (box[1] + box[3]) * sy
    page.mouse.move(x0, y0)
    page.mouse.down()
    page.mouse.move((x0 + x1) / 2, (y0 + y1) / 2, steps=4)
    page.mouse.move(x1, y1, steps=4)
    page.mouse.up()


def load_video(page, path: Path) -> str:
    page.set_input_files("#file-input", str(path))
    page.wait_for_function("['select', 'error'].includes(window.trackerDemo.phase)", timeout=30_000)
    return page.evaluate("window.trackerDemo.phase")


def load_shared_video(page, tmp_path: Path) -> Path:
    """Load the shared video, or its WebM transcode when this Chromium cannot decode H.264;
    returns the file the page plays."""
    if load_video(page, VIDEO) != "error":
        return VIDEO
    video = transcode_to_webm(VIDEO, tmp_path / "oneperson.webm", TRACK_SECONDS)
    assert load_video(page, video) == "select", "Chromium could not decode the WebM either"
    return video


@pytest.fixture(scope="module")
def browser():
    # The fake media flags give getUserMedia a synthetic camera (for the webcam test) and no
    # permission prompt; they change nothing for file playback.
    with sync_api.sync_playwright() as playwright:
        chromium = playwright.chromium.launch(
            executable_path=str(CHROMIUM),
            args=CHROMIUM_ARGS + ["--use-fake-device-for-media-stream", "--use-fake-ui-for-media-stream"],
        )
        yield chromium
        chromium.close()


def open_page(browser, url: str, problems: list[str]):
    page = browser.new_page(viewport={"width": 1200, "height": 900})
    page.on("pageerror", lambda exc: problems.append(f"page error: {exc}"))
    page.on("console", lambda msg: msg.type == "error" and problems.append(f"console: {msg.text}"))
    page.on("response", lambda r: r.status >= 400 and problems.append(f"{r.status} for {r.url}"))
    page.goto(url + "/")
    return page


def test_demo_page_tracks_a_video_live(browser, service_url, tmp_path):
    problems: list[str] = []
    page = open_page(browser, service_url, problems)
    try:
        assert "ASTABSCF" in page.title()
        assert page.evaluate("window.trackerDemo.phase") == "empty"

        video = load_shared_video(page, tmp_path)
        size = page.evaluate(
            "[document.getElementById('view').width, document.getElementById('view').height]"
        )
        assert size == [620, 370]

        page.select_option("#speed", PLAYBACK_RATE)
        draw_box(page, FIRST_BOX)
        drawn = page.evaluate("window.trackerDemo.box")
        assert drawn == pytest.approx(list(FIRST_BOX), abs=2.0)
        assert page.is_enabled("#start-button")

        page.click("#start-button")
        page.wait_for_function("window.trackerDemo.phase === 'tracking'", timeout=30_000)
        page.wait_for_function(
            f"document.getElementById('video').currentTime >= {TRACK_SECONDS}"
            " || window.trackerDemo.phase !== 'tracking'",
            timeout=90_000,
        )
        page.wait_for_timeout(300)  # let the frames in flight come back and be drawn
        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "demo-page.png"), full_page=True)

        readout = {
            name: page.text_content(f"#stat-{name}")
            for name in ("state", "confidence", "fps", "latency", "session")
        }
        page.click("#stop-button")
        demo = page.evaluate(
            "({phase: window.trackerDemo.phase, results: window.trackerDemo.results,"
            " errors: window.trackerDemo.errors, sessionId: window.trackerDemo.sessionId})"
        )
    finally:
        page.close()

    assert not problems, problems
    assert not demo["errors"], demo["errors"]
    results = demo["results"]
    assert demo["phase"] == "stopped" and demo["sessionId"]
    assert results[0]["seq"] == 0 and results[0]["state"] == "initialized"
    assert results[0]["box"] == pytest.approx(list(FIRST_BOX), abs=2.0)
    assert len(results) >= 15, f"only {len(results)} results came back"
    assert [r["seq"] for r in results] == sorted(r["seq"] for r in results)
    assert all(r["state"] in STATES and 0.0 <= r["confidence"] <= 1.0 for r in results)
    assert all(r["rttMs"] is not None and r["rttMs"] > 0 for r in results)

    # The readouts show what came back.
    assert readout["state"] in STATES and 0.0 <= float(readout["confidence"]) <= 1.0
    assert float(readout["fps"]) > 0 and readout["latency"].endswith(" ms")
    assert readout["session"] == demo["sessionId"]

    # The boxes follow the person: compare with core.Tracker on the same video's frames.
    stamps, frames = decoded_frames(video, TRACK_SECONDS)
    reference = reference_track(frames)
    errors = []
    for r in results[1:]:
        ref = reference[frame_at(stamps, r["tsMs"])]
        (bx, by), (rx, ry) = centre(r["box"]), centre(ref)
        errors.append(math.hypot(bx - rx, by - ry))
    last = results[-1]
    last_ref = reference[frame_at(stamps, last["tsMs"])]
    moved_ref = centre(last_ref)[0] - centre(FIRST_BOX)[0]
    moved_page = centre(last["box"])[0] - centre(FIRST_BOX)[0]
    summary = (
        f"{len(results)} results, median centre error {statistics.median(errors):.1f} px, "
        f"max {max(errors):.1f} px; person moved {moved_ref:.0f} px, page box {moved_page:.0f} px"
    )
    print(summary)
    assert last["tsMs"] >= (TRACK_SECONDS - 1.5) * 1000, "tracking stopped early: " + summary
    assert moved_ref > 60, "the reference says the person barely moved: " + summary
    assert statistics.median(errors) < 20, summary
    assert abs(moved_page - moved_ref) < 30, summary
    assert (ARTIFACTS / "demo-page.png").stat().st_size > 10_000


def test_demo_page_runs_a_short_clip_to_its_end(browser, service_url, tmp_path):
    """The `ended` path: the page finishes by itself and closes the stream."""
    problems: list[str] = []
    clip = transcode_to_webm(VIDEO, tmp_path / "clip.webm", 1.0)
    page = open_page(browser, service_url, problems)
    try:
        assert load_video(page, clip) == "select"
        draw_box(page, FIRST_BOX)
        page.click("#start-button")
        page.wait_for_function("window.trackerDemo.phase === 'finished'", timeout=60_000)
        page.wait_for_function("window.trackerDemo.ws === null", timeout=10_000)
        demo = page.evaluate(
            "({results: window.trackerDemo.results, hint: document.getElementById('hint').textContent})"
        )
    finally:
        page.close()
    assert not problems, problems
    assert len(demo["results"]) >= 3 and demo["hint"].startswith(
        f"Done: {len(demo['results'])} frames tracked"
    )
    assert all(r["state"] in STATES for r in demo["results"])


def test_demo_page_tracks_the_webcam(browser, service_url):
    """getUserMedia with Chromium's synthetic camera: draw a box, results come back live."""
    problems: list[str] = []
    page = open_page(browser, service_url, problems)
    try:
        page.click("#webcam-button")
        page.wait_for_function("window.trackerDemo.phase === 'select'", timeout=20_000)
        width, height = page.evaluate(
            "[document.getElementById('view').width, document.getElementById('view').height]"
        )
        assert width > 0 and height > 0
        box = (width * 0.3, height * 0.3, width * 0.25, height * 0.25)
        draw_box(page, box)
        assert page.evaluate("window.trackerDemo.box") == pytest.approx(list(box), abs=3.0)
        page.click("#start-button")
        page.wait_for_function("window.trackerDemo.results.length >= 5", timeout=60_000)
        page.click("#stop-button")
        results = page.evaluate("window.trackerDemo.results")
    finally:
        page.close()
    assert not problems, problems
    assert results[0]["state"] == "initialized"
    assert [r["seq"] for r in results] == sorted(r["seq"] for r in results)
    assert all(r["state"] in STATES and r["box"][2] > 0 for r in results)


def test_demo_page_retries_a_start_the_server_refuses_for_now(browser, service_factory, jpeg_sequence):
    """Room for one session, held by another client that keeps it alive: the page's in-band
    init is refused (429 too_many_sessions, then close 1013); the page says it retries, counts
    the tries, and starts tracking once the other session has expired."""
    from helpers.rest import FAST_CONFIG, KeepAlive, create_sid

    service = service_factory(
        {"TRACKER_REDIS_URL": "", "TRACKER_MAX_SESSIONS": 1, "TRACKER_SESSION_TTL_S": 2}
    )
    seq = jpeg_sequence
    holder = KeepAlive(
        service.url, create_sid(service.url, seq.frames[0], seq.first_box, FAST_CONFIG), seq.frames
    )
    holder.__enter__()
    problems: list[str] = []
    page = open_page(browser, service.url, problems)
    try:
        page.click("#webcam-button")
        page.wait_for_function("window.trackerDemo.phase === 'select'", timeout=20_000)
        width, height = page.evaluate(
            "[document.getElementById('view').width, document.getElementById('view').height]"
        )
        draw_box(page, (width * 0.3, height * 0.3, width * 0.25, height * 0.25))
        page.click("#start-button")
        page.wait_for_function("window.trackerDemo.retries >= 1", timeout=20_000)
        retrying = page.text_content("#hint")
        assert page.evaluate("window.trackerDemo.phase") == "starting"
        holder.stop()  # the other session expires 2 s after its last frame
        page.wait_for_function("window.trackerDemo.results.length >= 3", timeout=60_000)
        demo = page.evaluate(
            "({phase: window.trackerDemo.phase, retries: window.trackerDemo.retries,"
            " errors: window.trackerDemo.errors, shown: document.getElementById('stat-retries').textContent})"
        )
        page.click("#stop-button")
    finally:
        holder.stop()
        page.close()
    assert not problems, problems
    assert retrying.startswith("Server busy (too_many_sessions): retrying in"), retrying
    assert demo["phase"] == "tracking" and demo["retries"] >= 1 and demo["shown"] == str(demo["retries"])
    assert not demo["errors"], demo["errors"]


# A second object in oneperson.mp4's first frame (a patch of the background, right of the person).
SECOND_BOX = (420.0, 60.0, 80.0, 80.0)
ADDED_BOX = (40.0, 200.0, 70.0, 70.0)


def test_demo_page_tracks_two_boxes_and_adds_one_while_streaming(browser, service_url, tmp_path):
    """Two boxes drawn before Start (one labelled) make one two-target session; a third drawn
    while tracking is added on the next frame. Each target has its own colour and label in the
    readout, and the first target follows the person as the library does."""
    problems: list[str] = []
    page = open_page(browser, service_url, problems)
    try:
        video = load_shared_video(page, tmp_path)
        page.select_option("#speed", PLAYBACK_RATE)
        page.fill("#label-input", "person")
        draw_box(page, FIRST_BOX)
        draw_box(page, SECOND_BOX)
        drawn = page.evaluate("window.trackerDemo.boxes")
        assert [b["label"] for b in drawn] == ["person", None]
        assert drawn[0]["box"] == pytest.approx(list(FIRST_BOX), abs=2.0)
        assert drawn[1]["box"] == pytest.approx(list(SECOND_BOX), abs=2.0)
        page.click("#start-button")
        page.wait_for_function("window.trackerDemo.phase === 'tracking'", timeout=30_000)
        page.wait_for_function("window.trackerDemo.results.length >= 5", timeout=60_000)
        page.fill("#label-input", "added")
        draw_box(page, ADDED_BOX)
        page.wait_for_function("window.trackerDemo.results.some(r => r.targets.length === 3)", timeout=60_000)
        page.wait_for_function(
            f"document.getElementById('video').currentTime >= {TRACK_SECONDS}"
            " || window.trackerDemo.phase !== 'tracking'",
            timeout=90_000,
        )
        page.wait_for_timeout(300)
        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "demo-page-targets.png"), full_page=True)
        readout = page.eval_on_selector_all(
            "#stat-targets li",
            "items => items.map(i => [i.dataset.target, i.textContent,"
            " i.querySelector('.swatch').style.background])",
        )
        page.click("#stop-button")
        demo = page.evaluate("({results: window.trackerDemo.results, errors: window.trackerDemo.errors})")
    finally:
        page.close()
    assert not problems, problems
    assert not demo["errors"], demo["errors"]
    results = demo["results"]
    first = results[0]["targets"]
    assert [(t["id"], t["label"], t["state"]) for t in first] == [
        ("t0", "person", "initialized"),
        ("t1", None, "initialized"),
    ]
    added_at = next(i for i, r in enumerate(results) if len(r["targets"]) == 3)
    added = results[added_at]["targets"][2]
    assert (added["id"], added["label"], added["state"]) == ("t2", "added", "initialized")
    assert added["box"] == pytest.approx(list(ADDED_BOX), abs=2.0)
    assert all(len(r["targets"]) == 3 for r in results[added_at:])
    # the readout lists every target, each with its own colour
    assert [row[0] for row in readout] == ["t0", "t1", "t2"]
    assert readout[0][1].startswith("person: ") and readout[2][1].startswith("added: ")
    assert len({row[2] for row in readout}) == 3
    # the person's target follows the person as the library's one-target tracker does
    stamps, frames = decoded_frames(video, TRACK_SECONDS)
    reference = reference_track(frames)
    errors = [
        math.hypot(
            *(
                a - b
                for a, b in zip(
                    centre(r["targets"][0]["box"]), centre(reference[frame_at(stamps, r["tsMs"])])
                )
            )
        )
        for r in results[1:]
    ]
    assert len(results) >= 10 and statistics.median(errors) < 20, statistics.median(errors)


def test_demo_page_removes_a_target_while_streaming(browser, service_url, tmp_path):
    """Two unlabelled boxes; once tracking, the second target's remove control in the list sends
    `remove_target`: its box and list item go at once, the server confirms and frees it, and the
    first target goes on with the colour it had."""
    import httpx

    problems: list[str] = []
    page = open_page(browser, service_url, problems)
    try:
        load_shared_video(page, tmp_path)
        page.select_option("#speed", PLAYBACK_RATE)
        draw_box(page, FIRST_BOX)
        draw_box(page, SECOND_BOX)
        page.click("#start-button")
        page.wait_for_function("window.trackerDemo.results.length >= 5", timeout=60_000)
        swatch = "#stat-targets li[data-target='t0'] .swatch"
        colour_before = page.eval_on_selector(swatch, "s => s.style.background")
        assert page.eval_on_selector_all("#stat-targets li", "items => items.map(i => i.dataset.target)") == [
            "t0",
            "t1",
        ]
        page.click("#stat-targets button[data-remove='t1']")
        at_click = page.evaluate(
            "({shown: window.trackerDemo.last.targets.map(t => t.id), count: window.trackerDemo.results.length,"
            " items: [...document.querySelectorAll('#stat-targets li')].map(i => i.dataset.target)})"
        )
        page.wait_for_function(
            "document.getElementById('hint').textContent === 'Target t1 removed.'", timeout=30_000
        )
        page.wait_for_function(
            f"window.trackerDemo.results.length >= {at_click['count'] + 5}", timeout=60_000
        )
        after = page.evaluate(
            "({results: window.trackerDemo.results, errors: window.trackerDemo.errors,"
            " sessionId: window.trackerDemo.sessionId,"
            " items: [...document.querySelectorAll('#stat-targets li')].map(i => i.dataset.target)})"
        )
        colour_after = page.eval_on_selector(swatch, "s => s.style.background")
        page.click("#stop-button")
    finally:
        page.close()
    assert not problems, problems
    assert not after["errors"], after["errors"]
    assert at_click["shown"] == ["t0"] and at_click["items"] == ["t0"]
    results = after["results"]
    assert [t["id"] for t in results[0]["targets"]] == ["t0", "t1"]
    assert all([t["id"] for t in r["targets"]] == ["t0"] for r in results[at_click["count"] :])
    assert after["items"] == ["t0"] and colour_after == colour_before
    # the server freed it: the session lists the first target only
    body = httpx.get(f"{service_url}/v1/sessions/{after['sessionId']}", timeout=10).json()
    assert [t["target_id"] for t in body["targets"]] == ["t0"]
