"""The studio in a real browser: headless Chromium (Debian's ``chromium``, driven by Playwright
through that binary: nothing is downloaded) against ``cqi studio`` started as a user starts it.

On the README's main job: click leaf 12, make it turn left, evaluate, and check that the page
shows the edited tree and the rewards ``cqi eval`` prints for the downloaded edited policy and
the original one, on the same seeds. Screenshots go to the test's folder, and also to the folder
named by ``CQI_STUDIO_SCREENSHOTS`` when it is set (``CQI_STUDIO_SCREENSHOTS=docs`` refreshes
the README's pictures).
"""

from __future__ import annotations

import contextlib
import os
import queue
import re
import shutil
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

import cqi
from test_studio_support import EVAL, cartpole_policy, cqi_eval, train_main_job, unknown_env_policy

CHROMIUM = shutil.which("chromium") or next((p for p in ("/usr/bin/chromium",) if os.path.exists(p)), None)
pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="no chromium binary: install Debian's chromium package (.ci/run does)"
)
sync_api = pytest.importorskip("playwright.sync_api")
expect = sync_api.expect

# The machine's network is closed: without these, Chromium keeps trying to reach Google's services.
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--no-first-run",
    "--disable-sync",
    "--disable-quic",
    "--no-proxy-server",  # (the studio is on this machine: never ask a proxy for it)
]
SLOW = 60_000  # ms: evaluating and drawing (the first time in a process loads the compiled kernels)


@contextlib.contextmanager
def studio(policy: Path, *extra: str) -> Iterator[str]:
    """``cqi studio POLICY --port 0`` in its own process; yields the URL it prints."""
    command = [sys.executable, "-m", "cqi", "studio", str(policy), "--port", "0", *extra]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: lines.put(process.stdout.readline()), daemon=True).start()
    try:
        try:
            first = lines.get(timeout=60)
        except queue.Empty:
            pytest.fail("cqi studio printed no URL within 60 s")
        match = re.search(r"open (http://127\.0\.0\.1:\d+/(\?token=[\w-]+)?)", first)
        assert match, (first, process.stderr.read() if process.poll() is not None else "")
        yield match.group(1)
    finally:
        process.terminate()
        try:
            process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
        process.stdout.close()
        process.stderr.close()


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    profile = tmp_path_factory.mktemp("chromium-profile")  # a fresh --user-data-dir
    with sync_api.sync_playwright() as playwright:
        context = playwright.chromium.launch_persistent_context(
            str(profile),
            executable_path=CHROMIUM,
            args=CHROMIUM_ARGS,
            headless=True,
            viewport={"width": 1440, "height": 900},
            accept_downloads=True,
        )
        yield context
        context.close()


@pytest.fixture(scope="module")
def main_job(tmp_path_factory) -> Path:
    """The README's main job, run with the README's flags (in this process, without its pictures)."""
    return train_main_job(tmp_path_factory.mktemp("readme"))


@pytest.fixture(scope="module")
def main_studio(main_job) -> Iterator[str]:
    """One ``cqi studio`` on the main job for the tests that edit nothing (refused edits,
    explanations and evaluations leave the tree and its edit list as they were); each opens a
    page of its own."""
    with studio(main_job) as url:
        yield url


def open_page(browser, url):
    page = browser.new_page()
    problems: list[str] = []
    page.on("pageerror", lambda error: problems.append(f"page error: {error}"))
    page.on("console", lambda m: m.type == "error" and problems.append(f"console: {m.text}"))
    page.goto(url)
    return page, problems


def screenshot(page_or_part, tmp_path: Path, name: str, **options) -> None:
    """A picture of the page (from its top) or of one part of it."""
    if hasattr(page_or_part, "evaluate") and not hasattr(page_or_part, "bounding_box"):
        page_or_part.evaluate("window.scrollTo(0, 0)")
    page_or_part.screenshot(path=str(tmp_path / name), **options)
    folder = os.environ.get("CQI_STUDIO_SCREENSHOTS")
    if folder:
        shutil.copyfile(tmp_path / name, Path(folder) / name)


def shown(x: float, digits: int = 2) -> str:
    """A number as the page writes it (a real minus sign)."""
    return f"{x:.{digits}f}".replace("-", "\u2212")


def cell(page, which: str, field: str):
    return page.locator(f'#eval-result td[data-which="{which}"][data-field="{field}"]')


def boxes_of(page, selector: str) -> list[dict]:
    """The page boxes (left, top, right, bottom) of the elements ``selector`` names."""
    return page.eval_on_selector_all(
        selector,
        "els => els.map(e => { const r = e.getBoundingClientRect();"
        " return {left: r.left, top: r.top, right: r.right, bottom: r.bottom, text: e.textContent}; })",
    )


def overlap(a: dict, b: dict, margin: float = 0.0) -> bool:
    """Whether boxes ``a`` and ``b`` overlap, or come closer than ``margin`` side by side."""
    return (
        a["left"] - margin < b["right"] and b["left"] - margin < a["right"]
        and a["top"] < b["bottom"] and b["top"] < a["bottom"]
    )  # fmt: skip


def test_turn_left_instead_of_right_by_clicking_and_see_what_cqi_eval_says(browser, main_job, tmp_path):
    with studio(main_job) as url:
        page, problems = open_page(browser, url)
        leaf = page.locator('#tree [data-node="12"]')
        expect(leaf).to_contain_text("right")
        expect(page.locator("#summary")).to_contain_text("cqi/RobotNavA-v0 (recorded in the policy)")
        expect(page.locator("#tree .node")).to_have_count(13)
        expect(page.locator("#window-note")).to_be_hidden()  # (13 nodes: the whole tree)

        leaf.click()
        expect(page.locator("#node-details h3")).to_have_text("Leaf 12: action right")
        expect(page.locator("#node-details")).to_contain_text("hole_angle")  # its box
        page.click('#node-details button[data-action="left"]')
        expect(page.locator("#history li").nth(1)).to_contain_text("leaf 12: action right \u2192 left")
        expect(leaf).to_contain_text("left")
        expect(leaf).to_contain_text("\u270e")  # edited: not the action of its highest Q
        expect(page.locator("#text")).to_contain_text("[12] action: left")
        expect(page.locator("#node-details h3")).to_have_text("Leaf 12: action left")
        expect(page.locator("#summary")).to_contain_text("1 edit")
        expect(page.locator("#notice")).to_contain_text("leaf 12: action right \u2192 left")

        # Why does the robot turn there: a state of leaf 12, its path highlighted.
        page.click("#explain-node")
        expect(page.locator("#explanation")).to_contain_text("takes left after 5 tests")
        expect(page.locator("#tree .node.on-path")).to_have_count(6)

        # The README's evaluation: 50,000 steps at epsilon 0.05, seed 0 (the page's defaults).
        assert [page.input_value(f"#eval-{k}") for k in ("steps", "epsilon", "seed")] == ["50000", "0.05", "0"]
        page.click("#evaluate")
        expect(cell(page, "edited", "mean")).to_be_visible(timeout=SLOW)
        expect(page.locator(".episode img")).to_have_count(2, timeout=SLOW)
        expect(page.locator(".map img")).to_have_count(2, timeout=SLOW)
        expect(page.locator("#pictures")).to_contain_text("The edit changes the action in")

        with page.expect_download() as download:
            page.click("#download")
        saved = tmp_path / download.value.suggested_filename
        download.value.save_as(saved)
        assert saved.name == "policy_edited.json"
        edited_policy = cqi.load_policy(saved)
        original_policy = cqi.load_policy(main_job)
        assert edited_policy == original_policy.with_action(12, "left")
        assert edited_policy.metadata["edits"] == [{"edit": "set_action", "node": 12, "old": "right", "new": "left"}]
        assert edited_policy.metadata["env"] == original_policy.metadata["env"]

        for which, policy_file in (("edited", saved), ("original", main_job)):
            result = cqi_eval(policy_file, **EVAL)
            mean = cell(page, which, "mean")
            assert mean.inner_text() == shown(result["mean_episode_reward"]), which
            assert float(mean.get_attribute("title")) == result["mean_episode_reward"], which
            assert cell(page, which, "median").inner_text() == shown(result["median_episode_reward"]), which
            assert cell(page, which, "success").inner_text() == f"{100 * result['success_rate']:.1f}%", which
            assert cell(page, which, "episodes").inner_text() == str(result["n_episodes"]), which
        assert cell(page, "original", "mean").inner_text() != cell(page, "edited", "mean").inner_text()
        caption = page.locator("#eval-result caption").inner_text()
        assert caption.startswith("50,000 steps at epsilon 0.05, seed 0")
        page.set_viewport_size({"width": 1440, "height": 1100})
        page.evaluate("window.scrollTo(0, 0)")
        bottom = page.locator("#eval-result").bounding_box()
        screenshot(
            page,
            tmp_path,
            "studio.png",
            clip={"x": 0, "y": 0, "width": 1440, "height": bottom["y"] + bottom["height"] + 14},
        )
        page.set_viewport_size({"width": 1440, "height": 900})
        page.click("#toggle-animation")  # the last frames: the robot's whole path
        expect(page.locator("#toggle-animation")).to_have_text("\u25b6 Play")
        screenshot(page.locator("#effect-panel"), tmp_path, "studio_effect.png")

        # Undo and redo; the evaluation says it is out of date once the tree changes.
        page.click("#undo")
        expect(leaf).to_contain_text("right")
        expect(page.locator("#eval-result")).to_contain_text("The tree has changed since this evaluation")
        expect(page.locator("#history li").nth(1)).to_have_class(re.compile("undone"))
        page.click("#redo")
        expect(leaf).to_contain_text("left")

        assert not problems, problems

        # A refused edit is said in the page, and changes nothing (the browser logs the 422 itself).
        page.locator('#tree [data-node="0"]').click()
        page.click("#node-details button[type=submit]")  # (the threshold it has)
        expect(page.locator("#notice")).to_contain_text("Refused: branch 0 already tests at 3.53553")
        expect(page.locator("#history li")).to_have_count(2)
        assert problems == [
            "console: Failed to load resource: the server responded with a status of 422 (Unprocessable Entity)"
        ]
        page.close()


# -- the tester's findings on the page (issue 16, item 17), each on the README's main job -------
def test_edge_labels_never_overlap_each_other_nodes_or_ids(browser, main_studio):
    """Under dense branches (#3 and #10) "true" and "false" ran together (4 px apart: "true false");
    now every two labels side by side are at least 12 px apart."""
    url = main_studio
    page, problems = open_page(browser, url)
    expect(page.locator("#tree .node")).to_have_count(13)
    labels = boxes_of(page, "#tree .edge-label")
    assert len(labels) == 12 and sorted(b["text"] for b in labels) == ["false"] * 6 + ["true"] * 6
    for i, a in enumerate(labels):
        assert not any(overlap(a, b, margin=12) for b in labels[i + 1 :]), a
    for other in boxes_of(page, "#tree .node .box") + boxes_of(page, "#tree .node .node-id"):
        assert not any(overlap(label, other) for label in labels), other
    assert not problems, problems
    page.close()


def test_explained_values_show_every_digit(browser, main_studio):
    """A state's values have 17 significant digits; the explain boxes cut them off."""
    url = main_studio
    page, problems = open_page(browser, url)
    page.locator('#tree [data-node="12"]').click()
    page.click("#explain-node")
    expect(page.locator("#explanation")).to_contain_text("takes right after 5 tests")
    inputs = page.locator("#obs-fields input")
    values = [inputs.nth(i).input_value() for i in range(inputs.count())]
    assert len(values) == 4 and max(len(v) for v in values) >= 17, values
    fits = "els => els.map(e => e.scrollWidth <= e.clientWidth)"
    assert page.eval_on_selector_all("#obs-fields input", fits) == [True] * 4
    inputs.nth(0).fill("-1.2345678901234567e-308")  # the longest a float64 is written
    assert page.eval_on_selector_all("#obs-fields input", fits) == [True] * 4
    assert not problems, problems
    page.close()


def test_the_edits_list_names_the_loaded_file_once(browser, main_studio):
    """It opened with "loaded policy.json: 13 nodes \u2014 13 nodes"."""
    url = main_studio
    page, problems = open_page(browser, url)
    expect(page.locator("#history li")).to_have_text(["loaded policy.json \u2014 13 nodes, shown"])
    assert not problems, problems
    page.close()


def test_an_emptied_threshold_box_is_said_in_words(browser, main_studio):
    """It showed "threshold must be a number, got None": Python's None, in the page."""
    url = main_studio
    page, problems = open_page(browser, url)
    page.locator('#tree [data-node="0"]').click()
    page.fill("#threshold-input", "")
    page.click("#node-details button[type=submit]")
    expect(page.locator("#notice")).to_have_text(
        "Refused: enter a number as the new threshold of hole_distance (for example 3.536)"
    )
    expect(page.locator("#history li")).to_have_count(1)
    page.evaluate("fetch('/api/edit', {method: 'POST', headers: {'Content-Type': 'application/json'},"
                  " body: JSON.stringify({edit: 'set_threshold', node: 0, threshold: null})})"
                  ".then(r => r.json()).then(d => { window.refusal = d.error; })")  # fmt: skip
    page.wait_for_function("window.refusal !== undefined")
    assert page.evaluate("window.refusal") == "threshold is missing: give a number"  # (and from a script)
    assert problems == ["console: Failed to load resource: the server responded with a status of 400 (Bad Request)"]
    page.close()


def test_the_action_maps_say_what_the_dashed_square_is(browser, main_studio):
    url = main_studio
    page, problems = open_page(browser, url)
    page.fill("#eval-steps", "2000")
    page.click("#evaluate")
    expect(page.locator(".map img")).to_have_count(2, timeout=SLOW)
    expect(page.locator("#map-legend")).to_contain_text(
        "The dashed square is where episodes start (the robot is placed uniformly in it)"
    )
    assert not problems, problems
    page.close()


def test_a_cartpole_policy_edits_evaluates_and_says_what_it_cannot_show(browser, tmp_path):
    policy_file = cartpole_policy(tmp_path / "cartpole.json")
    with studio(policy_file) as url:
        page, problems = open_page(browser, url)
        page.locator('#tree [data-node="3"]').click()
        page.click('#node-details button[data-action="push_left"]')
        expect(page.locator("#history li")).to_have_count(2)
        page.fill("#eval-steps", "20000")
        page.click("#evaluate")
        expect(cell(page, "edited", "mean")).to_be_visible(timeout=SLOW)
        expect(page.locator(".episode img")).to_have_count(2, timeout=SLOW)
        expect(page.locator("#pictures")).to_contain_text("No action map: the action map draws RobotNav's world")
        expect(cell(page, "edited", "success")).to_have_text("not reported")
        with page.expect_download() as download:
            page.click("#download")
        saved = tmp_path / "cartpole_edited.json"
        download.value.save_as(saved)
        result = cqi_eval(saved, steps=20_000, epsilon=0.05, seed=0)
        assert cell(page, "edited", "mean").inner_text() == shown(result["mean_episode_reward"])
        page.locator('#tree [data-node="1"]').click()
        screenshot(page, tmp_path, "studio_cartpole.png", full_page=True)
        assert not problems, problems
        page.close()


def test_without_an_environment_the_page_says_why_it_cannot_evaluate(browser, tmp_path):
    with studio(unknown_env_policy(tmp_path / "bare.json")) as url:
        page, problems = open_page(browser, url)
        expect(page.locator("#env-line")).to_have_text(
            "Evaluation is not available: the policy does not record its environment; restart the studio with --env ID."
        )
        expect(page.locator("#evaluate")).to_be_disabled()
        page.fill('#obs-fields input[data-feature="0"]', "0.7")
        page.click("#explain")
        expect(page.locator("#explanation")).to_contain_text("takes a1 after 1 test")
        assert not problems, problems
        page.close()


def test_a_large_tree_is_a_window_the_person_opens_node_by_node(browser, tmp_path):
    """Beyond what a page can draw (here 8,191 nodes), the page says so, draws the top of the
    tree and opens a subtree from its marker; the path above it leads back."""
    import numpy as np

    n = 2**13 - 1
    ids = np.arange(n)
    inner = ids < (n - 1) // 2
    q = np.zeros((n, 2))
    q[ids, ids % 2] = 1.0
    policy = cqi.TreePolicy(
        np.where(inner, 0, -1), np.where(inner, 1.0 / (ids + 2), 0.0), np.where(inner, 2 * ids + 1, -1),
        np.where(inner, 2 * ids + 2, -1), q, feature_names=["x"], action_names=["a", "b"],
    )  # fmt: skip
    path = tmp_path / "big.json"
    cqi.save_policy(policy, path)
    with studio(path) as url:
        page, problems = open_page(browser, url)
        note = page.locator("#window-note")
        expect(note).to_contain_text("This tree has 8,191 nodes, more than the 1,023 this page draws")
        drawn = page.locator("#tree .node").count()
        assert 500 < drawn <= 1023
        # A subtree opens from the marker under its branch (here by keyboard: the drawing is wide) ...
        top = page.locator('#tree [data-node="0"]').get_attribute("transform").split(",")[1]  # the root's height
        marker = page.locator("#tree .more").first
        opened = int(marker.get_attribute("data-open"))
        marker.focus()
        page.keyboard.press("Enter")
        expect(note).to_contain_text(f"under node {opened}")
        expect(page.locator("#node-details h3")).to_contain_text(f"Branch {opened}:")
        size = int(2 ** (13 - int(np.log2(opened + 1))) - 1)
        expect(page.locator("#tree .node")).to_have_count(min(size, 1023))
        assert page.locator(f'#tree [data-node="{opened}"]').get_attribute("transform").split(",")[1] == top  # on top
        # ... the path above leads back, and the text form opens one too.
        note.locator("button", has_text="node 0").click()
        expect(page.locator("#tree .node")).to_have_count(drawn)
        if page.locator("#toggle-text").inner_text() == "Show text":  # (a wide tree: the diagram alone first)
            page.click("#toggle-text")
        line = page.locator("#text .line.open").last
        expect(line).to_contain_text("nodes not drawn (open them)")
        hidden = int(line.get_attribute("data-open"))
        line.click()
        expect(note).to_contain_text(f"under node {hidden}")
        assert not problems, problems
        page.close()


def test_beyond_loopback_the_page_opens_with_its_token(browser, main_job):
    with studio(main_job, "--host", "0.0.0.0") as url:
        assert "?token=" in url
        page, problems = open_page(browser, url)
        expect(page.locator("#tree .node")).to_have_count(13)
        assert "token" not in page.url  # (the cookie holds it from now on)
        page.locator('#tree [data-node="12"]').click()
        page.click('#node-details button[data-action="left"]')
        expect(page.locator("#history li")).to_have_count(2)
        assert not problems, problems
        anonymous = page.evaluate("fetch('/api/state', {credentials: 'omit'}).then(r => r.status)")
        assert anonymous == 401
        page.close()
