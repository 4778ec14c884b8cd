"""The viewer's pages in a real headless browser (Debian's chromium through selenium and
its chromedriver, nothing downloaded): the evaluation list, an episode stepped with the
keyboard with its images loaded, and a running evaluation whose progress changes on the
page without a reload. Skipped where chromium or chromedriver is not installed."""

from __future__ import annotations

import json
import shutil

import pytest

from orchestrator.viewer.app import create_viewer_app
from orchestrator.viewer.catalog import RUN_PLAN
from tests.orchestrator.dagger_helpers import wait_until

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not (CHROMIUM and CHROMEDRIVER),
                       reason="no chromium and chromedriver (make test installs them)"),
]


@pytest.fixture(scope="module")
def browser():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--window-size=1400,1000"):
        options.add_argument(arg)
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    driver.set_page_load_timeout(30)
    yield driver
    driver.quit()


def wait_for(condition, what: str, timeout: float = 15.0):
    return wait_until(condition, timeout, what)


def loaded_images(driver) -> list[str]:
    """The alt text of every <img> the browser decoded (natural size above zero)."""
    return driver.execute_script(
        "return Array.from(document.images).filter(i => i.complete && i.naturalWidth > 0).map(i => i.alt);")


def test_the_list_an_episode_and_stepping_with_the_keyboard(browser, live_server, run_root):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    base = live_server(create_viewer_app(run_root))
    browser.get(f"{base}/ui")
    rows = browser.find_elements(By.CSS_SELECTOR, "#evaluations tbody tr")
    assert [r.get_attribute("data-id") for r in rows] == ["eval-a"]
    assert browser.find_element(By.CSS_SELECTOR, "#chart svg rect") is not None
    browser.find_element(By.LINK_TEXT, "eval-a").click()
    wait_for(lambda: "/ui/evaluations/eval-a" in browser.current_url, what="the evaluation page")
    table = browser.find_elements(By.CSS_SELECTOR, "#episodes tbody tr")
    assert len(table) == 4
    # sorting by steps, then the other way, reorders the rows
    header = browser.find_element(By.XPATH, "//table[@id='episodes']//th[text()='steps']")

    def steps_column() -> list[int]:
        rows = browser.find_elements(By.CSS_SELECTOR, "#episodes tbody tr")
        return [int(r.find_elements(By.TAG_NAME, "td")[4].text) for r in rows]

    header.click()
    up = steps_column()
    header.click()
    down = steps_column()
    assert up == sorted(up) and down == sorted(up, reverse=True)

    browser.get(f"{base}/ui/evaluations/eval-a/episodes/reflect-sim_3_0")
    wait_for(lambda: {"goal", "obs_000", "obs_001", "future_000"} <= set(loaded_images(browser)),
             what="the frames of step 1 with its imagined future")
    chances = browser.find_elements(By.CSS_SELECTOR, "#candidates tbody tr")  # the proposal's best, with chances
    assert chances and "%" in chances[0].text
    # the browser decodes the episode's H.264 video: its first frame is there, of the size written
    wait_for(lambda: browser.execute_script("return document.getElementById('video').readyState >= 2;"),
             what="the video")
    assert browser.execute_script("return document.getElementById('video').videoWidth;") > 0

    browser.get(f"{base}/ui/evaluations/eval-a/episodes/expert_5_0")  # the expert's episode has several steps
    assert browser.find_element(By.ID, "step-label").text.startswith("1 / ")
    wait_for(lambda: {"goal", "obs_000", "obs_001"} <= set(loaded_images(browser)), what="the frames of step 1")
    browser.find_element(By.TAG_NAME, "body").send_keys(Keys.ARROW_RIGHT)
    assert browser.find_element(By.ID, "step-label").text.startswith("2 / ")
    wait_for(lambda: {"obs_001", "obs_002"} <= set(loaded_images(browser)), what="the frames of step 2")
    browser.find_element(By.TAG_NAME, "body").send_keys(Keys.ARROW_LEFT)
    assert browser.find_element(By.ID, "step-label").text.startswith("1 / ")
    assert "?step=0" in browser.current_url


def test_a_running_evaluation_shows_its_progress_without_a_reload(browser, live_server, live_run):
    from selenium.webdriver.common.by import By

    live, lines, plan = live_run(1)
    base = live_server(create_viewer_app(live))
    browser.get(f"{base}/ui/evaluations/live")
    browser.execute_script("window.notReloaded = true;")  # gone if the page reloads
    assert browser.find_element(By.ID, "progress").text == "1 / 4"
    with open(live / "results.jsonl", "a") as f:
        f.write("\n".join(lines[1:3]) + "\n")
    wait_for(lambda: browser.find_element(By.ID, "progress").text == "3 / 4", what="the progress")
    assert len(browser.find_elements(By.CSS_SELECTOR, "#episodes tbody tr")) == 3
    (live / RUN_PLAN).write_text(json.dumps({**plan, "status": "completed"}))
    with open(live / "results.jsonl", "a") as f:
        f.write(lines[3] + "\n")
    wait_for(lambda: browser.find_element(By.ID, "state").text == "completed", what="the state")
    assert browser.find_element(By.ID, "progress").text == "4 / 4"
    assert browser.execute_script("return window.notReloaded === true;")
