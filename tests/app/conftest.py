"""Fixtures shared by the app's browser tests."""

from __future__ import annotations

import pytest

from cram_teleop.testing import launch_chromium


@pytest.fixture(scope="module")
def browser():
    """Debian's headless Chromium through Playwright, one per module."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = launch_chromium(pw)
        try:
            yield b
        finally:
            b.close()
