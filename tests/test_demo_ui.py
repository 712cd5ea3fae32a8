"""The demo as a lab instrument, as a user meets it: the page at 390 px, refused values explained,
live plots with fixed ranges, a signal picker, keys, gains and the translation on the page, the same
names and acknowledgements in the page and the scene panel, loads and CMPs, and a handle on any link.

The browser tests drive one ``python -m app serve`` subprocess with Playwright and Debian's Chromium,
and save screenshots under the test's temporary folder (their paths are printed) to look at. The
geometry tests of the link handles run without a browser.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import httpx
import numpy as np
import pytest
from serving import CHROMIUM, HANG_S, UI_HANG_MS, chromium, ready_server, save_screenshot, wait_until

from app.control import VARIANTS
from app.robot import RobotConfig, load_scene_spec
from app.server.scene.gui import KEYS, LABELS
from app.server.scene.link_handles import (
    clicked_point,
    draggable,
    link_shapes,
    ray_mesh_distance,
    release_handle_command,
    set_handle_command,
    world_point,
)

if TYPE_CHECKING:
    from playwright.sync_api import Browser, Page

START_TIMEOUT_S = HANG_S  # a first start may compile the law
PHONE = {"width": 390, "height": 844}


# -- the link handles' geometry (no browser) -------------------------------------------------------
def test_a_ray_meets_a_sphere_where_the_algebra_says() -> None:
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.1)
    origin, direction = np.array([0.03, 0.02, 1.0]), np.array([0.0, 0.0, -2.0])
    t = ray_mesh_distance(origin, direction, np.asarray(sphere.vertices), np.asarray(sphere.faces))
    assert t is not None
    z_hit = origin[2] + t * direction[2]
    assert z_hit == pytest.approx(np.sqrt(0.1**2 - 0.03**2 - 0.02**2), abs=1e-3)  # the facets are flat
    assert ray_mesh_distance(np.array([0.5, 0.0, 1.0]), direction, sphere.vertices, sphere.faces) is None
    assert ray_mesh_distance(np.array([0.0, 0.0, -1.0]), direction, sphere.vertices, sphere.faces) is None  # behind


def test_a_click_on_a_link_lands_on_its_surface_in_its_own_frame() -> None:
    import mujoco

    model = load_scene_spec(RobotConfig()).compile()
    data = mujoco.MjData(model)
    data.qpos[:] = model.key("home").qpos
    mujoco.mj_kinematics(model, data)
    shapes = link_shapes(model)
    assert {n for n in shapes} == {model.body(b).name for b in range(model.nbody) if draggable(model.body(b).name)}
    assert "left/link4" in shapes and "left/base" not in shapes and "world" not in shapes
    shape = shapes["left/link4"]
    pos, quat = data.xpos[shape.body].copy(), data.xquat[shape.body].copy()
    target = pos + np.array([0.0, 0.0, 0.05])
    origin = target + np.array([1.5, 0.3, 0.4])
    point = clicked_point(shape, pos, quat, origin, target - origin)
    hit = world_point(pos, quat, point)
    # on the ray, and on the link's mesh: no vertex of the link is nearer the camera along the ray
    d = (target - origin) / np.linalg.norm(target - origin)
    assert np.linalg.norm(np.cross(hit - origin, d)) < 1e-9
    assert 0.0 < np.linalg.norm(hit - target) < 0.12  # in front of the aimed point, about a link radius
    R = np.empty(9)
    mujoco.mju_quat2Mat(R, quat)
    verts_w = shape.vertices @ R.reshape(3, 3).T + pos
    along = (verts_w - origin) @ d
    near_ray = np.linalg.norm(np.cross(verts_w - origin, d), axis=1) < 0.01
    assert (hit - origin) @ d <= along[near_ray].min() + 0.01


def test_the_handle_commands_are_the_agreed_ones_when_the_loop_has_them(monkeypatch: pytest.MonkeyPatch) -> None:
    from typing import NamedTuple

    from app.server import protocol

    if not hasattr(protocol, "SetHandle"):  # this branch's loop predates them: the scene says so
        assert set_handle_command("viser-1", "left/link4", np.zeros(3), np.ones(3), 200.0) is None
        assert release_handle_command("viser-1", "left/link4") is None

        class SetHandle(NamedTuple):
            client: str
            body: str
            point_body_m: tuple[float, float, float]
            target_world_m: tuple[float, float, float]
            stiffness_n_per_m: float

        class ReleaseHandle(NamedTuple):
            client: str
            body: str

        monkeypatch.setattr(protocol, "SetHandle", SetHandle, raising=False)
        monkeypatch.setattr(protocol, "ReleaseHandle", ReleaseHandle, raising=False)
    cmd: Any = set_handle_command(
        "viser-1", "left/link4", np.array([0.0, 0.01, 0.02]), np.array([0.5, 0.4, 0.7]), 200.0
    )
    assert cmd is not None
    assert (cmd.client, cmd.body, cmd.stiffness_n_per_m) == ("viser-1", "left/link4", 200.0)
    assert tuple(cmd.point_body_m) == (0.0, 0.01, 0.02) and tuple(cmd.target_world_m) == (0.5, 0.4, 0.7)
    rel: Any = release_handle_command("viser-1", "left/link4")
    assert (rel.client, rel.body) == ("viser-1", "left/link4")


# -- the browser -----------------------------------------------------------------------------------
pytest_browser = pytest.mark.skipif(not Path(CHROMIUM).exists(), reason=f"{CHROMIUM} is missing")


class Server:
    def __init__(self, client: httpx.Client, scene: str, log: Path, shots: Path) -> None:
        self.client, self.scene, self.log, self.shots = client, scene, log, shots
        self.base = str(client.base_url).rstrip("/")

    def get(self, path: str, **params: Any) -> Any:
        """A GET, retried while a loaded machine stalls the loop for a few seconds (503)."""
        deadline = time.monotonic() + 20.0
        while True:
            try:
                r = self.client.get(path, params=params)
            except httpx.TransportError:  # a timeout or a reset connection on a loaded machine
                assert time.monotonic() < deadline, f"GET {path} timed out; see {self.log}"
                continue
            if r.status_code != 503 or time.monotonic() > deadline:
                assert r.status_code == 200, r.text
                return r.json()
            time.sleep(0.05)

    def state(self) -> dict[str, Any]:
        out: dict[str, Any] = self.get("/api/state")
        return out

    def has(self, path: str) -> bool:
        return path in self.get("/openapi.json")["paths"]

    def post(self, path: str, body: dict[str, Any]) -> httpx.Response:
        """A POST, retried while a loaded machine stalls the loop (503 on a server that does not queue)."""
        deadline = time.monotonic() + 30.0
        while True:
            try:
                r = self.client.post(path, json=body)
            except httpx.TransportError:
                assert time.monotonic() < deadline, f"POST {path} failed; see {self.log}"
                continue
            if r.status_code != 503 or time.monotonic() > deadline:
                return r
            time.sleep(0.2)

    def act(self, what: str, action: Any, done: Any, attempts: int = 4) -> Any:
        """Do what a user does (a key, a click) until the server shows its effect. A loaded machine can
        stall the loop beyond health's limit, and the API then refuses the page's command (503); the user
        tries again. Each repeat is reported as a warning (in pytest's summary): a repeat on an idle machine
        hid a page that sent the wrong command (Space twice asked to pause twice)."""
        for attempt in range(attempts):
            action()
            try:
                return self.wait(what, done, timeout_s=20.0)
            except AssertionError:
                if attempt == attempts - 1:
                    raise
                warnings.warn(f"{what}: no effect within 20 s; doing it again (attempt {attempt + 2})", stacklevel=2)
                self.wait("the loop ready", lambda: self.client.get("/api/health").json()["ready"], 60.0)
        return None

    def wait(self, what: str, done: Any, timeout_s: float = 30.0) -> Any:
        return wait_until(done, f"{what} did not happen; see {self.log}", timeout_s, poll_s=0.05)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory, learned_data: Path) -> Iterator[Server]:
    pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    if not Path(CHROMIUM).exists():
        pytest.skip(f"{CHROMIUM} is missing")
    tmp = tmp_path_factory.mktemp("demo-ui")
    shutil.copytree(learned_data, tmp / "data")  # a server of its own: these tests change loads, CMPs and keys
    with ready_server(tmp / "data", tmp / "server.log", START_TIMEOUT_S, poll_s=0.2) as served:
        client, health = served.client, served.health
        scene = health.get("scene_url") or f"http://127.0.0.1:{health['viser_port']}/"
        shots = tmp / "screenshots"
        shots.mkdir()
        yield Server(client, scene, tmp / "server.log", shots)


@pytest.fixture(scope="module")
def browser(server: Server) -> Iterator[Browser]:
    with chromium() as b:
        yield b


def open_page(browser: Browser, server: Server, viewport: dict[str, int], scene: bool = False) -> Page:
    """The landing page, once it has enabled its controls (?scene=0 unless the scene is wanted)."""
    page = browser.new_context(viewport=viewport).new_page()
    page.goto(server.base + ("/" if scene else "/?scene=0"))
    sync_api = pytest.importorskip("playwright.sync_api")
    sync_api.expect(page.locator("#btn-reset")).to_be_enabled(timeout=UI_HANG_MS)
    return page


def shot(page: Page, server: Server, name: str, full: bool = True) -> Path:
    """Save a screenshot to look at (also into $DEMO_UI_SHOTS, which outlives pytest's temporary folders)."""
    path = server.shots / f"{name}.png"
    keep = os.environ.get("DEMO_UI_SHOTS")
    if save_screenshot(page, path, full_page=full) and keep:
        Path(keep).mkdir(parents=True, exist_ok=True)
        shutil.copy(path, Path(keep) / path.name)
    return path


@pytest.fixture(scope="module")
def page(browser: Browser, server: Server) -> Iterator[Page]:
    p = open_page(browser, server, {"width": 1400, "height": 900})
    yield p
    p.context.close()


def message(page: Page) -> str:
    return str(page.locator("#message").inner_text())


def wait_message(page: Page, pattern: str, timeout_s: float = HANG_S) -> str:
    """The page's message once it matches (HANG_S only catches a hang: a loaded machine answers slowly)."""
    deadline = time.monotonic() + timeout_s
    while not re.search(pattern, message(page)):
        assert time.monotonic() < deadline, f"the page said {message(page)!r}, not /{pattern}/"
        time.sleep(0.05)
    return message(page)


@pytest_browser
@pytest.mark.slow
def test_the_page_holds_at_390_px_without_horizontal_overflow(browser: Browser, server: Server) -> None:
    r = server.post("/api/runs/start", {"note": "a note long enough to need the whole width of a phone"})
    assert r.status_code == 200, r.text
    time.sleep(0.5)
    assert server.post("/api/runs/stop", {"run_id": r.json()["run_id"]}).status_code == 200
    phone = open_page(browser, server, PHONE)
    try:
        phone.wait_for_timeout(1500)  # the run table and plots fill in
        width = phone.evaluate("Math.max(document.documentElement.scrollWidth, document.body.scrollWidth)")
        assert width <= PHONE["width"], f"the page is {width} px wide at {PHONE['width']} px"
        for selector in (".card", "#push-form", "#gain-list", ".run-table"):
            assert phone.locator(selector).first.is_visible() or selector == "#gain-list"
        over = phone.evaluate(
            "[...document.querySelectorAll('.card')].filter(c => c.getBoundingClientRect().right > innerWidth + 1)"
            ".map(c => c.className)"
        )
        assert over == [], f"cards beyond the right edge: {over}"
        shot(phone, server, "page-390px")
    finally:
        phone.context.close()


@pytest_browser
def test_a_negative_push_peak_is_refused_with_the_reason(page: Page, server: Server) -> None:
    form = page.locator("#push-form")
    form.locator("input[name=peak_n]").fill("-5")
    error = page.locator("#push-error")
    server.act(  # the reason is PushProfile's (a stalled loop's 503 would come first: then the user retries)
        "the refusal",
        lambda: form.get_by_role("button", name=LABELS["push"], exact=True).click(),
        lambda: error.is_visible() and "-5" in error.inner_text(),
    )
    text = error.inner_text()
    assert "peak" in text and "-5" in text, text  # the server's reason (PushProfile's check)
    assert "magnitude" in text and "reverse the direction" in text, text  # and why
    assert form.locator("input[name=peak_n]").get_attribute("aria-invalid") is not None
    shot(page, server, "push-refused", full=False)
    form.locator("input[name=peak_n]").fill("20")
    assert not error.is_visible()


@pytest_browser
def test_live_plots_have_fixed_ranges_and_say_magnitude(page: Page, server: Server) -> None:
    page.wait_for_timeout(1500)  # a few history polls
    for arm in ("left", "right"):
        y = page.evaluate(
            f"(() => {{ const p = window.demoPage.plots['{arm}']; return [p.scales.y.min, p.scales.y.max]; }})()"
        )
        assert y[0] == 0 and y[1] >= 5, f"force plot of the {arm} arm spans {y}"  # at rest: at least 0..5 N
        label = page.evaluate(f"window.demoPage.plots['{arm}'].axes[1].label")
        assert "magnitude" in label and "[N]" in label
    y = page.evaluate("[window.demoPage.plots.errors.scales.y.min, window.demoPage.plots.errors.scales.y.max]")
    assert y[0] == 0 and y[1] >= 1
    assert "magnitude" in page.evaluate("window.demoPage.plots.errors.axes[1].label")
    shot(page, server, "live-plots")


@pytest_browser
def test_the_signal_picker_plots_any_column_per_arm_or_joint(page: Page, server: Server) -> None:
    r = server.post("/api/runs/start", {"decimation": 10, "note": "signal picker"})
    assert r.status_code == 200, r.text
    run_id = r.json()["run_id"]
    try:
        server.post("/api/push", {})
        page.wait_for_timeout(1500)
        server.wait("the run in the picker", lambda: run_id in page.locator("#sig-run").inner_text())
        page.locator("#sig-run").select_option(run_id)
        server.wait("its columns", lambda: page.locator("#sig-key option").count() > 10)
        keys = page.locator("#sig-key option").all_inner_texts()
        assert {"q", "tau_u", "applied_n", "e_rel", "hand_distance_m"} <= set(keys)
        page.locator("#sig-key").select_option("tau_u")
        joints = page.locator("#sig-index option").all_inner_texts()
        assert joints == server.state()["joint_names"]
        page.locator("#sig-index").select_option(joints[2])
        label = f"tau_u[{joints[2]}] [N m]"
        server.wait("the plot", lambda: page.evaluate("window.demoPage.plots.signal?.axes[1].label") == label)
        assert page.evaluate("window.demoPage.plots.signal.data[0].length") > 3
        page.locator("#sig-key").select_option("applied_n")
        page.locator("#sig-index").select_option("left")
        page.locator("#sig-part").select_option("y")
        server.wait(
            "the force plot",
            lambda: page.evaluate("window.demoPage.plots.signal.axes[1].label") == "applied_n[left].y [N]",
        )
        y = page.evaluate("[window.demoPage.plots.signal.scales.y.min, window.demoPage.plots.signal.scales.y.max]")
        assert y[0] <= -5 and y[1] >= 5, y  # a force: at least +-5 N
        shot(page, server, "signal-picker")
    finally:
        server.post("/api/runs/stop", {"run_id": run_id})
        server.post("/api/control", {"action": "reset"})


class ControlRequests:
    """The actions of a page's POST /api/control requests, in the order the page sends them."""

    def __init__(self, page: Page) -> None:
        self.page, self.asked = page, list[str]()
        page.on("request", self._note)

    def _note(self, request: Any) -> None:
        if request.url.endswith("/api/control") and request.method == "POST":
            self.asked.append(str(json.loads(request.post_data or "{}").get("action", "")))

    def heard(self, n: int) -> bool:
        """Whether n requests were sent (after letting Playwright's sync API deliver the page's events)."""
        self.page.wait_for_timeout(20)
        return len(self.asked) >= n

    def close(self) -> None:
        self.page.remove_listener("request", self._note)


@pytest_browser
def test_space_pressed_twice_at_once_pauses_then_resumes(page: Page, server: Server) -> None:
    """The second Space comes before the page has the first one's answer (or newer metrics): it still
    resumes. Before, the page toggled by the state it last heard of and asked to pause twice."""
    page.locator("body").click(position={"x": 5, "y": 5})
    assert not server.state()["paused"]
    controls = ControlRequests(page)
    try:
        page.keyboard.press("Space")
        page.keyboard.press("Space")
        server.wait("both requests", lambda: controls.heard(2))
    finally:
        controls.close()
    assert controls.asked == ["pause", "resume"]
    server.wait("the loop running again", lambda: not server.state()["paused"])
    server.wait("the button offering a pause", lambda: page.locator("#btn-pause").inner_text() == LABELS["pause"])


@pytest_browser
def test_keys_pause_step_reset_push_and_pick_variants(page: Page, server: Server) -> None:
    listed = [[k, w] for k, w in page.evaluate("window.demoPage.keys")]
    assert listed == [[k, w] for k, w in KEYS]  # the page and the scene panel list the same keys
    assert page.locator("#key-list dt").all_inner_texts() == [k for k, _ in KEYS]
    page.locator("body").click(position={"x": 5, "y": 5})
    server.act("pause", lambda: page.keyboard.press("Space"), lambda: server.state()["paused"])
    wait_message(page, rf"^{LABELS['pause']}: (done|queued)")
    tick = server.state()["tick"]
    page.keyboard.press(".")
    said = wait_message(page, rf"^{LABELS['step']}")
    actions = server.get("/openapi.json")["components"]["schemas"]["ControlRequest"]["properties"]["action"]
    if "step" in str(actions):
        server.wait("one step", lambda: server.state()["tick"] > tick)
    else:
        assert "refused" in said and "action" in said, said  # this server's API has no step yet: its reason
    server.act("resume", lambda: page.keyboard.press("Space"), lambda: not server.state()["paused"])
    for k, variant in enumerate(VARIANTS, start=1):
        server.act(
            f"variant {variant}",
            lambda k=k: page.keyboard.press(str(k)),
            lambda v=variant: server.state()["variant"] == v,
        )
    last = server.get("/api/events", after=0)["last_seq"]
    server.act(
        "the paper's push",
        lambda: page.keyboard.press("p"),
        lambda: any(e["kind"] == "push" for e in server.get("/api/events", after=last)["events"]),
    )
    server.act(
        "the reset",
        lambda: page.keyboard.press("r"),
        lambda: any(e["kind"] == "reset" for e in server.get("/api/events", after=last)["events"]),
    )
    page.locator("input[name=peak_n]").focus()  # typing in a field is typing, not a key command
    page.keyboard.press("r")
    page.wait_for_timeout(300)
    resets = [e for e in server.get("/api/events", after=last)["events"] if e["kind"] == "reset"]
    assert len(resets) == 1
    shot(page, server, "keys")


@pytest_browser
@pytest.mark.slow
def test_page_and_scene_use_the_same_names(page: Page, server: Server, browser: Browser) -> None:
    assert page.evaluate("window.demoPage.labels") == LABELS
    playing = server.state()["playing"]
    paused = server.state()["paused"]
    assert page.locator("#btn-pause").inner_text() == LABELS["resume" if paused else "pause"]
    assert page.locator("#btn-play").inner_text() == LABELS["stop" if playing else "play"]
    assert page.locator("#btn-reset").inner_text() == LABELS["reset"]
    assert page.locator("#btn-paper-push").inner_text() == LABELS["paper_push"]
    assert page.locator("#btn-compare").inner_text() == LABELS["compare"]
    assert page.locator("#btn-compare-off").inner_text() == LABELS["compare_off"]
    from test_browser_demo import open_scene

    # the panel's buttons only: no frame of the scene needed
    scene = open_scene(browser, server, 1400, 900, frames=0)  # type: ignore[arg-type]  # it needs .scene only
    try:
        sync_api = pytest.importorskip("playwright.sync_api")
        for key in ("pause", "step", "reset", "push", "paper_push", "compare", "compare_off"):
            sync_api.expect(scene.get_by_role("button", name=LABELS[key], exact=True)).to_have_count(1)
        sync_api.expect(
            scene.get_by_role("button", name=LABELS["stop" if playing else "play"], exact=True)
        ).to_have_count(1)
        for attempt in range(5):  # a loaded machine may rebuild the panel's nodes under the locator
            try:
                scene.get_by_role("button", name=LABELS["reset"], exact=True).dispatch_event("click", timeout=15_000)
                break
            except sync_api.Error:
                assert attempt < 4, f"the scene's {LABELS['reset']} button could not be clicked"
        ack = re.compile(rf"{LABELS['reset']}: (done|queued)")  # the API's acknowledgement, in the panel
        sync_api.expect(scene.get_by_text(ack)).to_be_visible(timeout=UI_HANG_MS)
        shot(scene, server, "scene-panel", full=False)
    finally:
        scene.context.close()


@pytest_browser
def test_gains_and_translation_from_the_page(page: Page, server: Server) -> None:
    page.locator("#gains summary").click()
    field = page.locator("input[data-gain=K_abs_pos_n_per_m]")
    server.wait("the gains shown", lambda: field.input_value() != "")
    before = server.get("/api/gains")["gains"]["K_abs_pos_n_per_m"]
    new = before * 0.8
    field.fill(f"{new:g}")
    server.act(
        "the gain applied",
        lambda: field.press("Enter") if field.input_value() == f"{new:g}" else field.fill(f"{new:g}"),
        lambda: abs(server.get("/api/gains")["gains"]["K_abs_pos_n_per_m"] - new) < 1e-6,
    )
    wait_message(page, r"K_abs_pos_n_per_m = .*: done")
    field.fill("-1")
    field.press("Enter")
    said = wait_message(page, "K_abs_pos_n_per_m refused")
    assert "allowed:" in said, said
    assert abs(server.get("/api/gains")["gains"]["K_abs_pos_n_per_m"] - new) < 1e-6  # nothing changed
    server.post("/api/gains", {"K_abs_pos_n_per_m": before})
    options = page.locator("#vft-translation option").evaluate_all("os => os.map(o => o.value)")
    assert "force" in options and "displacement" in options
    for value in ("displacement", "force"):

        def pick(value: str = value) -> None:
            other = next(o for o in options if o != value)  # a refused pick leaves the menu on it: re-pick
            if page.locator("#vft-translation").input_value() == value:
                page.locator("#vft-translation").select_option(other)
            page.locator("#vft-translation").select_option(value)

        server.act(f"the translation {value}", pick, lambda v=value: server.state()["vft_translation"] == v)
    shot(page, server, "gains")


@pytest_browser
@pytest.mark.slow
def test_load_and_cmp_controls_reach_the_api_or_say_why_not(page: Page, server: Server) -> None:
    form = page.locator("#load-form")
    form.locator("select[name=arm]").select_option("left")
    form.locator("input[name=kg]").fill("3.5")
    form.get_by_role("button", name="Set load").click()
    if server.has("/api/load"):
        server.wait("the load", lambda: server.state().get("load_kg", {}).get("left") == pytest.approx(3.5))
        wait_message(page, "load 3.50 kg on the left arm: (done|queued)")
    else:
        said = wait_message(page, "load refused")
        assert "has no /api/load (404 Not Found)" in said, said
    server.wait("the CMPs listed", lambda: page.locator("#cmp-run option").count() > 0)
    page.locator("#cmp-run-form").get_by_role("button").click()
    if server.has("/api/cmp"):
        wait_message(page, "CMP .* runs: (done|queued)")
    else:
        said = wait_message(page, "CMP refused")
        assert "has no /api/cmp (404 Not Found)" in said, said
    shot(page, server, "load-and-cmp")


@pytest_browser
@pytest.mark.slow
def test_a_click_on_a_link_puts_a_handle_there_or_says_why_not(browser: Browser, server: Server) -> None:
    import mujoco
    from test_browser_demo import open_scene, screen_point

    from app.server import protocol

    server.post("/api/control", {"action": "stop"})  # the arms hold still
    scene = open_scene(browser, server, 1400, 900)  # type: ignore[arg-type]  # it needs .scene only
    try:
        sync_api = pytest.importorskip("playwright.sync_api")
        model = load_scene_spec(RobotConfig()).compile()
        data = mujoco.MjData(model)
        st = server.state()
        names = st["joint_names"]
        for k, name in enumerate(names):
            data.qpos[model.jnt_qposadr[model.joint(name).id]] = st["q"][k]
        mujoco.mj_kinematics(model, data)
        body = model.body("left/link4").id
        capsule = next(
            g
            for g in range(model.ngeom)
            if model.geom_bodyid[g] == body and model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE
        )
        x, y = screen_point(scene, data.geom_xpos[capsule])  # the middle of the link's capsule
        scene.mouse.click(x, y)
        if hasattr(protocol, "SetHandle"):
            expected = re.compile(r"Handle on left/link[345]")  # that link, or a neighbour in front of it
        else:
            expected = re.compile("Dragging a link is not available")
        sync_api.expect(scene.get_by_text(expected)).to_be_visible(timeout=UI_HANG_MS)
        shot(scene, server, "link-click", full=False)
    finally:
        scene.context.close()
        server.post("/api/control", {"action": "play"})


@pytest_browser
@pytest.mark.slow
def test_keys_work_in_the_embedded_scene(browser: Browser, server: Server) -> None:
    """Focus in the scene's frame (a click on its empty floor): the page's keys still act."""
    embedded = open_page(browser, server, {"width": 1400, "height": 900}, scene=True)
    try:
        frame = embedded.frame_locator("#scene-frame iframe")
        sync_api = pytest.importorskip("playwright.sync_api")
        sync_api.expect(frame.get_by_text("Variant:")).to_be_visible(timeout=UI_HANG_MS)
        embedded.locator("#scene-frame iframe").click(position={"x": 30, "y": 400})  # the floor, far from the arms
        assert embedded.evaluate("document.activeElement.tagName") == "IFRAME"
        was = server.state()["paused"]
        server.act(
            "pause from the scene", lambda: embedded.keyboard.press("Space"), lambda: server.state()["paused"] != was
        )
        server.act(
            "resume from the scene", lambda: embedded.keyboard.press("Space"), lambda: server.state()["paused"] == was
        )
        shot(embedded, server, "page-with-scene", full=False)
    finally:
        embedded.context.close()


@pytest_browser
@pytest.mark.slow
def test_keys_work_on_the_standalone_scene_page(browser: Browser, server: Server) -> None:
    """/scene/ alone (viser's page, with the demo's key script added): the same keys act on the loop, once each."""
    before, names = server.state()["variant"], list(VARIANTS)
    page = browser.new_context(viewport={"width": 1200, "height": 800}).new_page()
    try:
        page.goto(server.base + "/scene/")
        sync_api = pytest.importorskip("playwright.sync_api")
        sync_api.expect(page.get_by_text("Variant:").first).to_be_visible(timeout=UI_HANG_MS)
        page.mouse.click(30, 700)  # the floor, far from the arms
        was = server.state()["paused"]
        server.act("pause on /scene/", lambda: page.keyboard.press("Space"), lambda: server.state()["paused"] != was)
        server.act("resume on /scene/", lambda: page.keyboard.press("Space"), lambda: server.state()["paused"] == was)
        server.act(
            f"variant {names[1]} on /scene/",
            lambda: page.keyboard.press("2"),
            lambda: server.state()["variant"] == names[1],
        )
        server.act(
            f"variant {names[-1]} on /scene/",
            lambda: page.keyboard.press(str(len(names))),
            lambda: server.state()["variant"] == names[-1],
        )
        # Space twice at once: the second press reads the state the first one left (it pauses, then resumes)
        controls = ControlRequests(page)
        page.keyboard.press("Space")
        page.keyboard.press("Space")
        server.wait("both requests", lambda: controls.heard(2))
        assert controls.asked == (["resume", "pause"] if was else ["pause", "resume"])
        server.wait("the loop as it was", lambda: server.state()["paused"] == was)
    finally:
        page.context.close()
        if before is not None:
            server.post("/api/switches", {"variant": before})
