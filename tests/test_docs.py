"""The documentation site: the strict build, the commands its pages show, the getting-started
usage. ``make test`` installs the ``docs`` extra, so a missing mkdocs fails here (no skip)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
sys.path.insert(0, str(DOCS / "_gen"))
import hooks  # noqa: E402  (docs/_gen/hooks.py, the build's hooks)

FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.MULTILINE | re.DOTALL)
SNIPPET = re.compile(r'^--8<-- "([^"]+)"$', re.MULTILINE)


def console_scripts() -> dict[str, str]:
    """pyproject.toml's ``[project.scripts]``: name -> ``module:function`` (read without
    tomllib, which Python 3.10 lacks)."""
    text = (ROOT / "pyproject.toml").read_text()
    section = text[text.index("[project.scripts]") :].split("\n[", 1)[0]
    scripts = dict(re.findall(r'^([\w-]+) = "([\w.]+:\w+)"$', section, re.MULTILINE))
    assert scripts, "no console scripts found in pyproject.toml"
    return scripts


def _env() -> dict[str, str]:
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1", SDL_VIDEODRIVER="dummy")
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    return env


def pages() -> list[Path]:
    """The site's Markdown pages (what mkdocs.yml's nav names) and the README."""
    nav = re.findall(r":\s+(\S+\.md)$", (ROOT / "mkdocs.yml").read_text(), re.MULTILINE)
    assert len(nav) >= 15, nav
    return [DOCS / p for p in nav] + [ROOT / "README.md"]


def expand_snippets(text: str) -> str:
    """The page as pymdownx.snippets includes it: ``--8<-- "FILE"`` and ``"FILE:SECTION"``
    (between ``--8<-- [start:SECTION]`` and ``[end:SECTION]`` markers)."""

    def include(m: re.Match) -> str:
        name, _, section = m.group(1).partition(":")
        body = (ROOT / name).read_text()
        if section:
            start = body.index(f"--8<-- [start:{section}]")
            body = body[body.index("\n", start) + 1 : body.index(f"<!-- --8<-- [end:{section}]")]
        return body

    return SNIPPET.sub(include, text)


def code_blocks(path: Path, languages: tuple[str, ...]) -> list[str]:
    text = expand_snippets(path.read_text())
    return [body for lang, body in FENCE.findall(text) if lang in languages]


# ---------------------------------------------------------------------------- the build
def test_the_site_builds_strictly_and_offline(tmp_path):
    site = tmp_path / "site"
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)],
        cwd=ROOT,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    for page in pages()[:-1]:
        html = site / page.relative_to(DOCS).with_suffix(".html")
        assert html.is_file(), html
        text = html.read_text()
        # nothing left unexpanded: every directive and include was replaced
        assert "gen:" not in re.sub(r"<code>.*?</code>", "", text), html
        assert "--8&lt;--" not in text, html
    # offline: file:// links end in .html and the search index ships as a script
    assert (site / "search" / "search_index.js").is_file()
    assert 'href="guide/env-single.html"' in (site / "index.html").read_text()
    # ... and nothing is fetched from the network: no remote script, stylesheet or font (the
    # search worker's file:// shim is the site's own, docs/assets/javascripts/file-worker.js)
    for html in site.rglob("*.html"):
        text = html.read_text()
        remote = re.findall(r'<(?:script|link)\b[^>]*(?:src|href)="(?:https?:)?//[^"]*"', text)
        assert not remote, (html, remote)
        if "bundle." in text:
            depth = len(html.relative_to(site).parts) - 1
            shim = f'<script src="{"../" * depth}assets/javascripts/file-worker.js"></script>'
            assert shim in text, html
    assert (site / "assets" / "javascripts" / "file-worker.js").is_file()
    # generated content is there: the task's tables, the env summary, the results, the GIFs
    single = (site / "guide" / "env-single.html").read_text()
    assert "robot_rel_pos" in single and "reward_termination" in single
    assert "rollout_single.gif" in single and (site / "assets" / "rollout_single.gif").is_file()
    overview = (DOCS / "results" / "study" / "overview.md").read_text().splitlines()[3]
    assert overview.split("|")[1].strip() in (site / "guide" / "benchmark.html").read_text()
    changelog = (site / "changelog.html").read_text()
    assert "v0: initial release" in changelog and "Package 0.6.0" in changelog


def test_the_gifs_are_small_and_each_page_embeds_its_own():
    gifs = sorted((DOCS / "assets").glob("rollout_*.gif"))
    assert len(gifs) >= 5
    for gif in gifs:
        assert gif.stat().st_size < 400_000, gif
    for name in ("single", "vector", "pettingzoo", "torchrl", "benchmarl"):
        assert f"rollout_{name}.gif" in (DOCS / "guide" / f"env-{name}.md").read_text()


def test_the_hooks_refuse_what_they_do_not_know():
    page = "guide/x.md"
    with pytest.raises(hooks.PluginError, match="unknown directive gen:nope"):
        hooks.expand("nope", "", page)
    with pytest.raises(hooks.PluginError, match="unknown table 'nope'"):
        hooks.expand("task", "nope", page)
    with pytest.raises(hooks.PluginError, match="no section 'Nope'"):
        hooks.expand("docstring", 'cotransport_env.gym_env.CoTransportEnv section="Nope"', page)
    with pytest.raises(hooks.PluginError, match="unknown env"):
        hooks.expand("summary", "nope", page)


def test_docstrings_become_markdown():
    doc = textwrap.dedent(
        """\
        See :class:`~cotransport_env.task.TaskSpec` and :func:`cotransport_env.task.of`::

        >>> 1 + 1
        2

        after"""
    )
    assert hooks.markdown_of_docstring(doc).splitlines() == [
        "See `TaskSpec` and `cotransport_env.task.of`:",
        "",
        "```pycon",
        ">>> 1 + 1",
        "2",
        "```",
        "",
        "after",
    ]


# ---------------------------------------------------------------------------- the commands
def shown_commands() -> list[str]:
    """Every CLI the pages' shell blocks run: ``python -m <module>`` and the console scripts."""
    scripts = console_scripts()
    found: set[str] = set()
    for page in pages():
        for block in code_blocks(page, ("bash", "sh", "")):
            found.update(re.findall(r"python -m ([A-Za-z_][\w.]*\w)(?![\w.<])", block))
            found.update(s for s in re.findall(r"\b(cotransport-[\w-]+)", block) if s in scripts)
    return sorted(found)


def test_the_pages_show_the_clis():
    commands = shown_commands()
    for expected in ("training.train_ppo", "training.compare", "baselines.reproduce_paper"):
        assert expected in commands, commands
    assert "cotransport-train" in commands


def test_every_command_shown_on_the_pages_answers_help():
    """One process runs each command's ``--help`` as ``python -m`` (or the console script)
    would; each must exit 0 and print its usage, and none may do its work instead."""
    scripts = console_scripts()
    commands = shown_commands()
    driver = textwrap.dedent(
        """
        import contextlib, importlib, io, json, runpy, sys, warnings
        # runpy's note on a module a console script imported earlier in this process
        warnings.filterwarnings("ignore", "'.*' found in sys.modules", RuntimeWarning)
        scripts, results = json.loads(sys.argv[1]), {}
        for name in json.loads(sys.argv[2]):
            out, code = io.StringIO(), None
            sys.argv = [name, "--help"]
            try:
                with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
                    if name in scripts:
                        module, func = scripts[name].split(":")
                        getattr(importlib.import_module(module), func)()
                    else:
                        runpy.run_module(name, run_name="__main__", alter_sys=True)
            except SystemExit as exc:
                code = exc.code
            except BaseException as exc:
                code = repr(exc)
            results[name] = [code, out.getvalue()[:2000]]
        print(json.dumps(results))
        """
    )
    proc = subprocess.run(
        [sys.executable, "-c", driver, json.dumps(scripts), json.dumps(commands)],
        cwd=ROOT,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    results = json.loads(proc.stdout.strip().splitlines()[-1])
    bad = {
        name: out
        for name, (code, out) in results.items()
        if code not in (0, None) or "usage:" not in out or not out.lstrip().startswith("usage:")
    }
    assert not bad, bad
    assert set(results) == set(commands)


# ---------------------------------------------------------------------------- usage
def test_the_getting_started_usage_runs():
    blocks = code_blocks(DOCS / "index.md", ("python",))
    assert blocks, "docs/index.md shows no Python usage"
    for block in blocks:
        exec(compile(block, "docs/index.md", "exec"), {"__name__": "getting_started"})


def test_the_readme_stays_a_front_page():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 200
    assert "docs/assets/rollout_single.gif" in readme
    for command in ("make demo", "make test", "make docs"):
        assert command in readme
