"""MkDocs hooks that write the site's generated content at build time (mkdocs.yml, ``hooks:``).

A page asks for generated content with a directive alone on its line::

    <!-- gen:docstring cotransport_env.gym_env.CoTransportEnv -->
    <!-- gen:docstring cotransport_env.gym_env.CoTransportEnv section="Version History" -->
    <!-- gen:summary single -->             (single, vector, torchrl, benchmarl)
    <!-- gen:task observation -->           (a table of the task declaration, see TASK)
    <!-- gen:version -->                    (the package version)

and the hook replaces it by the docstring (its reST roles as code, its doctests as ``pycon``
blocks), a summary table read off a freshly made env, or a table written from
``cotransport_env.task``. An unknown directive, object or section fails the build, naming it.
Generated result files (``docs/results``, ``docs/paper``, ``benchmarks/results``) are included
as they are with ``pymdownx.snippets`` (``--8<-- "docs/results/study/overview.md"``).
"""

from __future__ import annotations

import importlib
import inspect
import re
import shlex

from mkdocs.exceptions import PluginError

DIRECTIVE = re.compile(r"^<!-- gen:([\w-]+)(?: (.*?))? -->[ \t]*$", re.MULTILINE)
ROLE = re.compile(r":(?:class|func|data|meth|attr|mod|exc|obj):`(~?)([^`]+)`")


# ---------------------------------------------------------------------------- docstrings
def _import(path: str):
    """The object at a dotted path (a module, or attributes of one)."""
    parts = path.split(".")
    for k in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:k]))
        except ModuleNotFoundError as exc:
            if exc.name is not None and not path.startswith(exc.name):
                raise  # a dependency is missing, not the path
            continue
        for attr in parts[k:]:
            obj = getattr(obj, attr)
        return obj
    raise PluginError(f"gen:docstring: cannot import {path!r}")


def markdown_of_docstring(doc: str) -> str:
    """A docstring as Markdown: reST roles (``:class:`~a.B` ``) become code spans and doctest
    blocks (``>>>`` up to the next blank line) fenced ``pycon`` blocks."""
    doc = ROLE.sub(
        lambda m: f"`{m.group(2).rsplit('.', 1)[-1] if m.group(1) else m.group(2)}`", doc
    )
    doc = re.sub(r"::$", ":", doc, flags=re.MULTILINE)  # reST's literal-block marker
    out: list[str] = []
    lines = doc.splitlines()
    k = 0
    while k < len(lines):
        line = lines[k]
        if line.lstrip().startswith(">>>"):
            indent = line[: len(line) - len(line.lstrip())]
            block = []
            while k < len(lines) and lines[k].strip():
                block.append(lines[k][len(indent) :])
                k += 1
            out += [f"{indent}```pycon", *(indent + b for b in block), f"{indent}```"]
            continue
        out.append(line)
        k += 1
    return "\n".join(out)


def docstring_section(doc: str, title: str) -> str:
    """The body of the ``## title`` section of a docstring (up to the next ``## ``)."""
    match = re.search(rf"^## {re.escape(title)}\n(.*?)(?=^## |\Z)", doc, re.MULTILINE | re.DOTALL)
    if match is None:
        raise PluginError(f"gen:docstring: no section {title!r}")
    return match.group(1).strip()


def docstring(path: str, section: str | None = None) -> str:
    obj = _import(path)
    if not obj.__doc__:
        raise PluginError(f"gen:docstring: {path} has no docstring")
    doc = inspect.cleandoc(obj.__doc__)
    if section is not None:
        doc = docstring_section(doc, section)
    return markdown_of_docstring(doc)


# ---------------------------------------------------------------------------- summaries
def _table(rows: list[tuple[str, str]]) -> str:
    lines = ["| | |", "|---|---|"]
    lines += [f"| {a} | {b.replace('|', chr(92) + '|')} |" for a, b in rows]
    return "\n".join(lines)


def _box(space) -> str:
    return f"`Box({space.low.min():g}, {space.high.max():g}, {space.shape}, {space.dtype})`"


def summary(kind: str) -> str:
    """A PettingZoo-style summary table, read off an env made with the default config."""
    import gymnasium as gym

    import cotransport_env
    from cotransport_env.config import TransportConfig

    cfg = TransportConfig()
    n, dim = cfg.n_robots, cfg.dim
    common = f"default `n_robots={n}`, `dim={dim}`"
    if kind == "single":
        env = gym.make(cotransport_env.ENV_ID)
        rows = [
            ("Import", f'`gymnasium.make("cotransport_env:{cotransport_env.ENV_ID}")`'),
            ("Actions", "Continuous, one policy for all robots"),
            ("Action space", f"{_box(env.action_space)}: `(N*dim,)`, {common}"),
            ("Observation space", f"{_box(env.observation_space)}: `(N*dim + 4*dim,)`"),
            ("Render modes", ", ".join(f"`{m}`" for m in env.metadata["render_modes"])),
            ("Episode length", f"{cfg.episode_steps} control steps of {cfg.control_dt} s"),
        ]
        env.close()
    elif kind == "vector":
        from cotransport_env.vector_env import CoTransportVectorEnv

        env = CoTransportVectorEnv(num_envs=8)
        rows = [
            ("Import", "`from cotransport_env.vector_env import CoTransportVectorEnv`"),
            ("Also", '`gymnasium.make_vec(..., vectorization_mode="vector_entry_point")`'),
            ("Batch", "`num_envs` copies of the single env (here 8)"),
            ("Action space", f"{_box(env.action_space)}: `(K, N*dim)`, {common}"),
            ("Observation space", f"{_box(env.observation_space)}: `(K, N*dim + 4*dim)`"),
            ("Autoreset", f"`{env.metadata['autoreset_mode']}` (default)"),
        ]
        env.close()
    elif kind == "torchrl":
        from cotransport_env.torchrl import CoTransportTorchRLEnv

        env = CoTransportTorchRLEnv(num_envs=8)
        obs = env.full_observation_spec
        rows = [
            ("Import", "`from cotransport_env.torchrl import CoTransportTorchRLEnv`"),
            ("Batch size", f"`{list(env.batch_size)}` (`num_envs=8`), {common}"),
            ("Group", '`"robots"`, one agent per robot'),
            ("Action", f"`{tuple(env.full_action_spec['robots', 'action'].shape)}`"),
        ]
        for key in obs.keys(True, True):
            name = key if isinstance(key, str) else ", ".join(f'"{k}"' for k in key)
            rows.append((f"Observation `({name})`", f"`{tuple(obs[key].shape)}`"))
        rows.append(("Reward", f"`{tuple(env.full_reward_spec['robots', 'reward'].shape)}`"))
        rows.append(("Done keys", ", ".join(f"`{k}`" for k in env.done_keys)))
        env.close()
    elif kind == "benchmarl":
        from cotransport_env.benchmarl import CONFIG_PATH, CoTransportTaskEnum

        task = CoTransportTaskEnum.TRANSPORT.get_task()
        env = task.get_env_fun(8, True, 0, "cpu")()
        rows = [
            ("Import", "`from cotransport_env.benchmarl import CoTransportTaskEnum`"),
            ("Task", "`CoTransportTaskEnum.TRANSPORT.get_task(config=None)`"),
            ("Config", f"`{CONFIG_PATH.relative_to(CONFIG_PATH.parents[3])}`"),
            ("Env", f"`{type(env).__name__}`, batch `{list(env.batch_size)}` (8 envs)"),
            ("Group map", f"`{task.group_map(env)}`"),
            ("Continuous / discrete actions", f"{task.supports_continuous_actions()} / "
             f"{task.supports_discrete_actions()}"),
            ("Max steps", f"{task.max_steps(env)}"),
        ]  # fmt: skip
        env.close()
    else:
        raise PluginError(f"gen:summary: unknown env {kind!r} (single, vector, torchrl, benchmarl)")
    return _table(rows)


# ---------------------------------------------------------------------------- task tables
def _scenario_matrix() -> str:
    from cotransport_env import task

    names = list(task.SCENARIOS)
    header = ["knob", *(f"`{s}`" for s in names)]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for knob in task.KNOBS:
        cells = [
            f"`{task.SCENARIOS[s][knob.name]!r}`" if knob.name in task.SCENARIOS[s] else "·"
            for s in names
        ]
        lines.append(f"| `{knob.name}` (neutral `{knob.neutral!r}`) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _episode_parameters() -> str:
    """Each hidden parameter: its sim array, meaning, and in which scenarios it is drawn
    (``active`` evaluated on each preset's config) from how many uniforms."""
    from cotransport_env import task
    from cotransport_env.config import TransportConfig

    configs = {s: TransportConfig(scenario=s) for s in task.SCENARIOS}
    rows = []
    for p in task.EPISODE_PARAMETERS:
        drawn = [f"`{s}` ({p.n_uniforms(c)})" for s, c in configs.items() if p.active(c)]
        rows.append(
            (f"``sim.{p.array}``", p.meaning, ", ".join(drawn) or "none", f"``{p.neutral(configs['nominal'])!r}``")
        )  # fmt: skip
    header = ("Array", "Meaning", "Drawn in (uniforms per episode)", "Otherwise")
    return task.docstring_table(header, rows)


def _action_stages() -> str:
    from cotransport_env import task

    rows = [(f"``{s.name}``", s.meaning) for s in task.ACTION_STAGES]
    return task.docstring_table(
        ("Stage (in order)", "What it does to the commanded velocity"), rows
    )


def _sensors() -> str:
    from cotransport_env import task

    rows = [(f"``{s.state}``", f"``{s.knob}``", ", ".join(s.bounds)) for s in task.SENSORS]
    return task.docstring_table(
        ("World array read with noise", "Knob (std)", "Bounds widened"), rows
    )


def _info_fields() -> str:
    from cotransport_env import task

    rows = [(f"``{f.name}``", f.meaning, f.unit) for f in task.INFO_FIELDS]
    return task.docstring_table(("Info key", "Meaning", "Unit"), rows)


def _reward_terms() -> str:
    from cotransport_env import task

    rows = [(f"``{t.name}``", t.formula) for t in task.REWARD_TERMS]
    return task.docstring_table(("Term (info key)", "Value"), rows)


def _task_table(name: str) -> str:
    from cotransport_env import task

    tables = {
        "observation": task.observation_table,
        "agent_observation": task.agent_observation_table,
        "rewards": _reward_terms,
        "info": _info_fields,
        "termination": task.termination_table,
        "starts": task.start_list,
        "scenarios": task.scenario_table,
        "knobs": task.knob_table,
        "scenario_matrix": _scenario_matrix,
        "episode_parameters": _episode_parameters,
        "action_stages": _action_stages,
        "sensors": _sensors,
    }
    if name not in tables:
        raise PluginError(f"gen:task: unknown table {name!r}; the tables: {sorted(tables)}")
    return markdown_of_docstring(tables[name]())


# ---------------------------------------------------------------------------- the study
def study_summary(path: str = "docs/results/study/study_summary.json") -> str:
    """The study's jobs and wall times from the summary it writes
    (``training.evaluation.study``: every job's kind, status and wall time, the backend, the
    lanes, the whole study's recorded job time (``job_seconds``) and the last invocation's
    wall time)."""
    import json
    from pathlib import Path

    file = Path(__file__).resolve().parents[2] / path
    summary = json.loads(file.read_text())
    missing = [k for k in ("jobs", "lanes", "backend", "package_version", "job_seconds")
               if k not in summary]  # fmt: skip
    if missing:
        raise PluginError(f"{path} has no {missing} (not written by this version's study)")
    jobs = summary["jobs"].values()
    rows = [
        ("package version", summary["package_version"]),
        ("backend, jobs side by side", f"{summary['backend']}, {summary['lanes']}"),
        ("jobs by status", ", ".join(f"{n} {s}" for s, n in sorted(summary["counts"].items()))),
    ]
    for kind, what in (("gains", "gain searches"), ("train", "training runs"),
                       ("compare", "comparisons")):  # fmt: skip
        walls = [j["wall_seconds"] for j in jobs
                 if j.get("kind") == kind and isinstance(j.get("wall_seconds"), int | float)]  # fmt: skip
        if walls:
            rows.append((what, f"{len(walls)}, {sum(walls):.0f} s of job time "
                               f"({min(walls):.0f}-{max(walls):.0f} s each)"))  # fmt: skip
    times = summary["job_seconds"]
    if not isinstance(times, dict) or not {"total", "untimed"} <= times.keys():
        raise PluginError(f"{path}: job_seconds has no total and untimed (got {times!r})")
    total, untimed = times["total"], times["untimed"]
    rows.append(("all recorded job time over the lanes",
                 f"{total / summary['lanes'] / 3600:.2f} h (a study from nothing; "
                 f"{len(untimed)} untimed job(s) not counted: "
                 f"{', '.join(untimed) or 'none'})"))  # fmt: skip
    if "wall_seconds" in summary:
        rows.append(("the last invocation, wall", f"{summary['wall_seconds'] / 60:.1f} min"))
    return _table(rows)


# ---------------------------------------------------------------------------- the hook
def expand(name: str, args: str, where: str) -> str:
    words = shlex.split(args)
    try:
        if name == "docstring":
            options = dict(w.split("=", 1) for w in words[1:])
            return docstring(words[0], options.get("section"))
        if name == "summary":
            return summary(*words)
        if name == "task":
            return _task_table(*words)
        if name == "study-summary":
            return study_summary(*words)
        if name == "version":
            import cotransport_env

            return cotransport_env.__version__
    except PluginError as exc:
        raise PluginError(f"{where}: {exc}") from exc
    except (TypeError, ValueError, IndexError) as exc:
        raise PluginError(f"{where}: bad directive gen:{name} {args!r}: {exc}") from exc
    raise PluginError(
        f"{where}: unknown directive gen:{name} (docstring, summary, task, study-summary, version)"
    )


def on_page_markdown(markdown: str, page, config, files) -> str:
    where = page.file.src_path
    markdown = DIRECTIVE.sub(lambda m: expand(m.group(1), m.group(2) or "", where), markdown)
    if "<!-- gen:version -->" in markdown:  # the one directive allowed inside a line
        markdown = markdown.replace("<!-- gen:version -->", expand("version", "", where))
    return markdown


# Material's offline plugin loads its worker shim from unpkg.com, which a reader without a
# network cannot reach; the site ships its own (docs/assets/javascripts/file-worker.js).
REMOTE_WORKER_SHIM = re.compile(r'<script src="https://unpkg\.com/iframe-worker/shim"></script>')
LOCAL_WORKER_SHIM = "assets/javascripts/file-worker.js"


def on_post_page(output: str, page, config) -> str:
    depth = page.url.count("/")  # use_directory_urls is off: "guide/speed.html" is one down
    local = f'<script src="{"../" * depth}{LOCAL_WORKER_SHIM}"></script>'
    return REMOTE_WORKER_SHIM.sub(lambda _: local, output)


def on_post_template(output: str, template_name: str, config) -> str:
    # the static templates (404.html) are written at the site's root
    return REMOTE_WORKER_SHIM.sub(lambda _: f'<script src="{LOCAL_WORKER_SHIM}"></script>', output)
