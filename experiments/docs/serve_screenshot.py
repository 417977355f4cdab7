"""The README's picture of `jmandril serve`: the page in headless Chromium after one
sampled demo, adapted, on a trained run.

    .venv/bin/python experiments/docs/serve_screenshot.py RUN --data data/spriteworld \
        --out docs/serve.png

Needs Debian's chromium and chromium-driver, and selenium (the dev extra).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import threading


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", help="a SpriteWorld mandril or pretrain run")
    p.add_argument("--data", default="data/spriteworld")
    p.add_argument("--out", default="docs/serve.png")
    p.add_argument("--split", default="test_new_positions")
    p.add_argument("--task", type=int, default=0)
    args = p.parse_args(argv)
    if not (shutil.which("chromium") and shutil.which("chromedriver")):
        raise SystemExit("serve_screenshot: error: needs chromium and chromedriver "
                         "(apt-get install chromium chromium-driver).")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select, WebDriverWait

    from jmandril import serve

    page = serve.DemoPage(args.run, args.data)
    server = serve.make_server(page, port=0)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    options = webdriver.ChromeOptions()
    options.binary_location = shutil.which("chromium")
    with tempfile.TemporaryDirectory() as profile:
        for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic",
                     "--no-first-run", "--disable-background-networking",
                     "--disable-component-update", "--disable-sync",
                     "--window-size=1060,1130", f"--user-data-dir={profile}"):
            options.add_argument(flag)
        driver = webdriver.Chrome(service=Service(shutil.which("chromedriver")),
                                  options=options)
        try:
            driver.get(f"http://127.0.0.1:{server.server_port}/")
            wait = WebDriverWait(driver, 120)
            state = lambda d: d.find_element(By.TAG_NAME, "body").get_attribute(  # noqa: E731
                "data-state")
            wait.until(lambda d: state(d) == "task")
            Select(driver.find_element(By.ID, "split")).select_by_value(args.split)
            index = driver.find_element(By.ID, "index")
            index.clear()
            index.send_keys(str(args.task))
            driver.execute_script("document.getElementById('index').onchange()")
            wait.until(lambda d: state(d) == "task")
            driver.find_element(By.ID, "sampled").click()
            driver.find_element(By.ID, "adapt").click()
            wait.until(lambda d: state(d) == "adapted")
            driver.save_screenshot(args.out)
        finally:
            driver.quit()
            server.shutdown()
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
