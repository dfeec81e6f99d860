"""The README and docs/ point at files that exist: a moved page or test file breaks a link."""

import argparse
import re
from pathlib import Path

import pytest

import run_fit
from core import cli

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def page_id(page: Path) -> str:
    return str(page.relative_to(ROOT))


@pytest.mark.parametrize("page", PAGES, ids=page_id)
def test_relative_links_name_files_that_exist(page):
    text = page.read_text(encoding="utf-8")
    targets = re.findall(r"\]\(([^)#\s]+)\)", text)
    local = [t for t in targets if "://" not in t]
    missing = [t for t in local if not (page.parent / t).exists()]
    assert not missing, f"{page_id(page)} links to missing files: {missing}"


@pytest.mark.parametrize("page", PAGES, ids=page_id)
def test_the_test_files_a_page_names_exist(page):
    text = page.read_text(encoding="utf-8")
    named = set(re.findall(r"`(tests/test_[\w*]+\.py)`", text))
    missing = [name for name in sorted(named) if not list(ROOT.glob(name))]
    assert not missing, f"{page_id(page)} names test files that do not exist: {missing}"


def test_every_docs_page_is_linked_from_the_readme():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    unlinked = [page_id(p) for p in PAGES[1:] if f"]({page_id(p)})" not in readme]
    assert not unlinked, f"docs pages the README never links to: {unlinked}"


def options(parser: argparse.ArgumentParser) -> dict[str, list[str]]:
    """Every --option of ``parser``, by command for one with subcommands ("" for none)."""
    found: dict[str, list[str]] = {"": []}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                found.update({name: options(sub)[""]})
        found[""] += [o for o in action.option_strings if o.startswith("--") and o != "--help"]
    return found


@pytest.mark.parametrize("page, parser", [("docs/run_fit.md", run_fit.build_parser),
                                          ("docs/cli.md", cli.build_parser)])
def test_every_option_is_in_its_reference_page_or_the_readme(page, parser):
    text = "\n".join((ROOT / name).read_text(encoding="utf-8") for name in (page, "README.md"))
    missing = [f"{command} {option}".strip() for command, names in options(parser()).items()
               for option in names if not re.search(re.escape(option) + r"(?![\w-])", text)]
    assert not missing, f"{page} and the README never mention {missing}"
