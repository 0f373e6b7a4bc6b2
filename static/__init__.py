"""The site's web assets (dashboard and device page), shipped as package data so a wheel install serves them."""

from pathlib import Path

STATIC_DIR = Path(__file__).resolve().parent
