"""The MLflow UI as a researcher uses it, in a real headless Chromium: after a sweep, the
experiment's runs table shows the children under their parent with the CD column, a child's
figures are among its artifacts, and the parent's comparison table opens.

Needs Debian's chromium and chromium-driver (scripts/setup.sh installs them as root) and the
selenium package (dev extra); skipped with a message otherwise. Screenshots are written to
$OBSGUIDE_TEST_ARTIFACTS (default outputs/test-artifacts/mlflow_ui/).
"""
from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import pytest

from tests.conftest import REPO, mlflow_api as _api

CHROMIUM, DRIVER = shutil.which("chromium"), shutil.which("chromedriver")
CHROME_FLAGS = ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                "--disable-background-networking", "--disable-component-update", "--disable-sync",
                "--disable-dev-shm-usage", "--window-size=1600,1000")


def _artifacts_dir() -> Path:
    folder = Path(os.environ.get("OBSGUIDE_TEST_ARTIFACTS", REPO / "outputs" / "test-artifacts")) / "mlflow_ui"
    folder.mkdir(parents=True, exist_ok=True)
    return folder


@pytest.fixture
def browser(tmp_path):
    """Headless Chromium driven by Selenium, with a fresh profile."""
    if not (CHROMIUM and DRIVER):
        pytest.skip("Debian's chromium and chromium-driver are not installed (scripts/setup.sh installs them as root)")
    webdriver = pytest.importorskip("selenium.webdriver", reason="selenium is not installed (pip install '.[dev]')")
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    options = Options()
    options.binary_location = CHROMIUM
    for flag in (*CHROME_FLAGS, f"--user-data-dir={tmp_path / 'profile'}"):
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service(DRIVER), options=options)
    try:
        yield driver
    finally:
        driver.quit()


def _wait_for_text(driver, text: str, within: str = "", timeout: float = 40):
    """The innermost element (under an XPath prefix ``within``) whose text contains ``text``."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support import expected_conditions as ec
    from selenium.webdriver.support.ui import WebDriverWait

    quoted = json.dumps(text)
    return WebDriverWait(driver, timeout).until(ec.presence_of_element_located(
        (By.XPATH, f"{within}//*[contains(normalize-space(.), {quoted}) and not(.//*[contains(normalize-space(.), {quoted})])]")))


def _row(driver, text: str):
    """The runs-table row showing ``text``."""
    from selenium.webdriver.common.by import By

    return _wait_for_text(driver, text, within="//*[@role='row']").find_element(By.XPATH, "./ancestor::*[@role='row'][1]")


def _show_metric_column(driver, metric: str) -> None:
    """Tick ``metric`` in the runs table's Columns menu (what a researcher does once)."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    driver.find_element(By.CSS_SELECTOR, "[data-testid='column-selection-dropdown']").click()
    panel = driver.find_element(By.CSS_SELECTOR, "[data-testid='column-selector-panel']")
    panel.find_element(By.CSS_SELECTOR, "input[placeholder='Search columns']").send_keys(metric)
    time.sleep(0.5)
    panel.find_element(By.XPATH, f".//strong[normalize-space(text())={json.dumps(metric)}]/../../..").click()
    driver.find_element(By.TAG_NAME, "body").send_keys(Keys.ESCAPE)


def test_the_runs_table_compares_the_sweep_and_the_parent_holds_its_comparison(mlflow_server, browser):
    from selenium.webdriver.common.by import By

    shots = _artifacts_dir()
    experiment = _api(mlflow_server, "experiments/get-by-name?experiment_name=table2")["experiment"]
    assert {t["key"]: t["value"] for t in experiment.get("tags", [])}["mlflow.experimentKind"] == "custom_model_development"
    runs = _api(mlflow_server, "runs/search", {"experiment_ids": [experiment["experiment_id"]], "max_results": 100})["runs"]
    kind = {r["info"]["run_id"]: {t["key"]: t["value"] for t in r["data"]["tags"]}.get("obsguide.kind") for r in runs}
    parent = next(r for r in runs if kind[r["info"]["run_id"]] == "sweep")
    children = [r for r in runs if kind[r["info"]["run_id"]] == "job"]
    base = f"{mlflow_server}/#/experiments/{experiment['experiment_id']}"

    browser.get(f"{base}/runs?workflowType=machine_learning")
    _row(browser, parent["info"]["run_name"]).find_element(By.CSS_SELECTOR, "button").click()
    for child in children:
        _row(browser, child["info"]["run_name"])
    _show_metric_column(browser, "cd")
    cds = [next(m["value"] for m in c["data"]["metrics"] if m["key"] == "cd") for c in children]
    time.sleep(1.5)
    page = browser.find_element(By.TAG_NAME, "body").text
    browser.save_screenshot(str(shots / "runs_table.png"))
    assert all(str(cd)[:4] in page for cd in cds), f"the CD column does not show every child's CD {cds}"

    child_id = children[0]["info"]["run_id"]
    browser.get(f"{base}/runs/{child_id}/artifacts/figures")
    for folder in ("align_score", "render_observations", "sample"):
        _wait_for_text(browser, folder)
    browser.save_screenshot(str(shots / "child_figures.png"))

    browser.get(f"{base}/runs/{parent['info']['run_id']}/artifacts/comparison/comparison.md")
    _wait_for_text(browser, "one row per run")
    for child in children:
        _wait_for_text(browser, child["info"]["run_name"])
    browser.save_screenshot(str(shots / "parent_comparison.png"))
