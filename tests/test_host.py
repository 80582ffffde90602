"""The process-wide settings of ``import pmlum_jax`` are visible and can be opted out of."""

import json
import subprocess
import sys

import pytest

CODE = (
    "import json, os; import pmlum_jax as pj; s = pj.host_settings(); "
    "s['XLA_FLAGS'] = os.environ.get('XLA_FLAGS', ''); print(json.dumps(s))"
)


def _settings(env):
    out = subprocess.run([sys.executable, "-c", CODE], env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_import_applies_and_reports_the_settings():
    env = {
        k: v
        for k, v in __import__("os").environ.items()
        if k not in ("XLA_FLAGS", "PMLUM_JAX_XLA_FLAGS", "PMLUM_JAX_X64")
    }
    s = _settings(env)
    assert s["jax_enable_x64"] and s["x64_enabled_by_pmlum_jax"]
    assert "--xla_force_host_platform_device_count" in s["XLA_FLAGS"]
    assert all(f in s["XLA_FLAGS"] for f in s["xla_flags_added"]) and s["xla_flags_added"]


def test_opt_outs_leave_the_process_alone():
    env = {k: v for k, v in __import__("os").environ.items() if k != "XLA_FLAGS"}
    s = _settings(dict(env, PMLUM_JAX_XLA_FLAGS="0", PMLUM_JAX_X64="0", PMLUM_JAX_CACHE="0"))
    assert s["xla_flags_added"] == [] and s["XLA_FLAGS"] == "" and not s["jax_enable_x64"]
    assert s["compilation_cache_dir"] is None and not s["cache_set_by_pmlum_jax"]
    assert s["devices"] == 1


def test_a_users_own_flag_is_kept():
    env = {k: v for k, v in __import__("os").environ.items() if k != "PMLUM_JAX_XLA_FLAGS"}
    s = _settings(dict(env, XLA_FLAGS="--xla_force_host_platform_device_count=3"))
    assert s["devices"] == 3 and "--xla_force_host_platform_device_count=3" in s["XLA_FLAGS"]
    assert not any("device_count" in f for f in s["xla_flags_added"])


ROLLOUT = (
    "import json, jax, pmlum_jax as pj; hits = []; "
    "jax.monitoring.register_event_listener(lambda e, **k: hits.append(e) if e.endswith('cache_hits') else None); "
    "c = pj.paper_case('AAP1', 'A'); c.pop('meta'); "
    "scn = pj.make_scenario(c.pop('arm'), c.pop('q0'), c.pop('q_d'), **c); "
    "m = pj.rollout(scn, 20)[0]; print(json.dumps([len(hits), float(m['max_abs_tau'])]))"
)


def _python(code, env, *flags):
    """Run ``code`` in a fresh interpreter; its last line of output."""
    out = subprocess.run([sys.executable, *flags, "-c", code], env=env, capture_output=True, text=True, check=True)
    return out.stdout.strip().splitlines()[-1]


def _entries(folder):
    return [p for p in folder.iterdir() if p.name.endswith("-cache")]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """A cache folder after two fresh processes: the first wrote its entry unbounded (as
    pmlum_jax did before the bound), the second, bounded, loaded it. (env, folder, entry, runs)."""
    folder = tmp_path_factory.mktemp("cache") / "xla"
    env = dict(__import__("os").environ, PMLUM_JAX_CACHE=str(folder))
    env.pop("JAX_COMPILATION_CACHE_MAX_SIZE", None)
    runs = [json.loads(_python(ROLLOUT, dict(env, JAX_COMPILATION_CACHE_MAX_SIZE="-1")))]
    (first,) = _entries(folder)
    runs.append(json.loads(_python(ROLLOUT, env, "-W", "error::UserWarning")))
    return env, folder, first, runs


def test_a_second_process_loads_the_compiled_rollout_from_the_cache(cache):
    from pmlum_jax.host import CACHE_MAX_BYTES

    env, _, _, runs = cache
    assert _settings(env)["compilation_cache_max_size"] == CACHE_MAX_BYTES
    assert runs[0][0] == 0 and runs[1][0] >= 1  # compiled, then loaded
    assert runs[0][1] == runs[1][1]  # the same executable: the same bits


@pytest.mark.slow  # two more processes that compile
def test_a_bounded_cache_takes_new_entries_and_evicts_the_least_recently_used(cache):
    """Beside an entry written unbounded, a bounded process still writes new entries (JAX's
    warning that it cannot is an error here); with room for one, the next compilation evicts
    the least recently used."""
    env, folder, first, _ = cache
    _python(ROLLOUT.replace("rollout(scn, 20)", "rollout(scn, 21)"), env, "-W", "error::UserWarning")
    assert len(_entries(folder)) == 2
    bound = str(first.stat().st_size * 3 // 2)
    _python(ROLLOUT.replace("rollout(scn, 20)", "rollout(scn, 22)"), dict(env, JAX_COMPILATION_CACHE_MAX_SIZE=bound))
    entries = _entries(folder)
    assert len(entries) == 1 and first not in entries
