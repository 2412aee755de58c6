"""Random command lines (hypothesis): every one exits 0, 1 or 2, never with a traceback, and a
failure says so in exactly one line, the last (compute/cli.py; issue 13).

``cli.main`` runs in-process on a tiny valid scene, so a few hundred cases take seconds; paths
mix the scene, missing files, folders, files where folders are expected and folders holding
earlier renders.
"""

from __future__ import annotations

import atexit
import json
import shutil
import tempfile
from pathlib import Path

from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from analytic import circular_geometry, cube_scene_dict
from xray_projector.compute import cli

ROOT = Path(tempfile.mkdtemp(prefix="xray-cli-fuzz-"))
atexit.register(shutil.rmtree, ROOT, True)
SCENE = ROOT / "scene.json"
SCENE.write_text(json.dumps(cube_scene_dict(circular_geometry(detector=(8, 6), pixel_size=(12.0, 12.0), views=3))))
(ROOT / "not_json.json").write_text("{ not json")
(ROOT / "a_file").write_text("x")
(ROOT / "folder").mkdir()

# Text without NUL (argv cannot hold one) and without lone surrogates.
junk = st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"), max_size=12)
paths = st.one_of(
    st.sampled_from(["scene.json", "not_json.json", "missing.json", "a_file", "folder", "a_file/below", "out", "out2"]),
    junk,
)
views = st.one_of(st.sampled_from(["0:2", "1", "-1", ":", "::-1", "2:", "0:0", "1:2:0", "9", "a:b", "", "-4",
                                   "0:3:2", "99999999999999999999"]), junk)
devices = st.one_of(st.sampled_from([",", "", "0:0", "cpu", "99:99", "0:0,0:0", "0:0,", " "]), junk)
outputs = st.one_of(st.lists(st.sampled_from(cli.OUTPUT_KINDS + ("colour",)), max_size=3).map(",".join), junk)
options = st.lists(st.one_of(
    st.tuples(st.just("--out"), paths), st.tuples(st.just("--views"), views),
    st.tuples(st.just("--device"), devices), st.tuples(st.just("--outputs"), outputs),
    st.tuples(st.just("--strategy"), st.sampled_from(["local", "global", "fast"])),
    st.sampled_from([("--overwrite",), ("--resume",), ("--no-preview",), ("-v",), ("--help",), ("--version",)]),
    st.tuples(junk),
), max_size=6)
commands = st.one_of(
    st.tuples(st.sampled_from(["render", "devices", "rendr", ""]), st.lists(paths, max_size=2), options),
    # Mostly valid render command lines, so that option combinations reach the rendering and the folder.
    st.tuples(st.just("render"), st.just(["scene.json"]),
              st.tuples(st.tuples(st.just("--out"), st.sampled_from(["out", "out2"])), options).map(lambda t: [t[0], *t[1]])),
)


def argv_of(command, positional, chosen) -> list[str]:
    argv = [command] if command else []
    argv += [str(ROOT / p) if p and "/" not in p and not p.startswith("-") else p for p in positional]
    for option in chosen:
        argv += [option[0]] + [str(inside_root(x)) if option[0] == "--out" else x for x in option[1:]]
    return argv


def inside_root(junk: str) -> Path:
    """An output folder under ROOT whatever the text: renders never land outside it."""
    return ROOT / junk.replace("..", "__").lstrip("/")


@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(commands)
def test_random_command_lines_exit_0_1_or_2_with_one_line_errors(capsys, monkeypatch, case):
    monkeypatch.chdir(ROOT)  # relative paths, "" included, resolve under ROOT, not the checkout
    argv = argv_of(*case)
    try:
        code = cli.main(argv)
    except SystemExit as exc:  # pragma: no cover - main must return its code, never exit
        raise AssertionError(f"{argv}: main raised SystemExit({exc.code})") from None
    err = capsys.readouterr().err
    event(f"exit {code}")
    assert code in (0, 1, 2), (argv, code, err)
    assert "Traceback" not in err, (argv, err)
    errors = [line for line in err.splitlines() if "error:" in line]
    if code:
        assert len(errors) == 1 and err.rstrip("\n").splitlines()[-1] == errors[0], (argv, code, err)
    else:
        assert not errors, (argv, err)
    for folder in ("out", "out2"):
        if len(list((ROOT / folder).glob("view_*"))) > 6:  # keep a few renders around, not every one
            shutil.rmtree(ROOT / folder)
