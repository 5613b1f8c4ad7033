"""The ABR diagnosis and per-session scripts, end to end at tiny sizes (slow: two compiles)."""

import pytest

import train as cli
from benchmarks import abr_diagnose, abr_sessions

TINY = [
    "--env-kwargs", '{"num_chunks": 12}', "--num-iterations", "2", "--eval-every", "2",
    "--num-inputs", "2", "--rollouts-per-input", "2", "--num-test-inputs", "4",
    "--hidden-sizes", "8", "--progress", "none",
]  # fmt: skip


@pytest.mark.slow
def test_abr_sessions_restores_every_seed_and_pairs_it_with_the_heuristics(tmp_path, capsys):
    run = tmp_path / "run"
    assert cli.main(["--preset", "abr", "--num-seeds", "2", "--run-dir", str(run), *TINY]) == 0
    traces = tmp_path / "traces"
    traces.mkdir()
    (traces / "t").write_text("0 1.0\n1 3.0\n2 0.5\n")
    record = abr_sessions.main([str(run), "--test-trace-dir", str(traces)])
    assert set(record["rows"]) == {
        "a2c + state (greedy)", "a2c + state (sample)", "buffer_based", "bola", "rate_based",
        "fast_mpc", "robust_mpc", "oracle_mpc",
    }  # fmt: skip
    assert record["rows"]["a2c + state (greedy)"]["members"] == 2  # both seeds
    assert len(record["per_session_qoe"]["robust_mpc"][0]) == 1  # one session per trace
    out = capsys.readouterr().out
    assert "| robust_mpc |" in out and "one session from the start of each of the 1 trace of" in out
    sampled = abr_sessions.main([str(run), "--test-trace-dir", str(traces), "--test-trace-sample"])
    assert len(sampled["per_session_qoe"]["robust_mpc"][0]) == 4  # the run's num_test_inputs
    assert sampled["sessions"] == 4 and "4 draws (trace, random offset)" in sampled["where"]


@pytest.mark.slow
def test_abr_diagnose_tests_each_sweep_member_greedy_and_sampled(tmp_path):
    out = tmp_path / "d.json"
    record = abr_diagnose.main(
        ["--iterations", "2", "--test-inputs", "3", "--sweep", "learning_rate=1e-3,1e-4",
         "--set", 'env_kwargs={"num_chunks": 12}', "hidden_sizes=[8]", "--out", str(out)]
    )  # fmt: skip
    learned = [name for name in record["rows"] if name.startswith("state ")]
    assert len(learned) == 4 and out.is_file()  # 2 settings x greedy/sample


@pytest.mark.slow
def test_abr_heuristics_pairs_every_heuristic_on_the_same_sessions(tmp_path, capsys):
    from benchmarks import abr_heuristics

    traces = tmp_path / "traces"
    traces.mkdir()
    for name, mbps in (("a", 1.0), ("b", 3.0), ("c", 0.6)):
        (traces / name).write_text(f"0 {mbps}\n1 {mbps / 2}\n")
    argv = ["--num-chunks", "8", "--heuristics", "bola", "robust_mpc", "oracle_mpc"]
    record = abr_heuristics.main([*argv, "--test-trace-dir", str(traces)])
    assert record["sessions"] == 3 and "each of the 3 traces of" in record["where"]
    assert set(record["rows"]) == {"bola", "robust_mpc", "oracle_mpc (oracle)"}
    assert record["rows"]["bola"]["wins_vs_robust_mpc"]["pairs"] == 3
    assert "| oracle_mpc (oracle) |" in capsys.readouterr().out
    sampled = abr_heuristics.main(
        [*argv[:2], "--heuristics", "bola", "--test-trace-dir", str(traces),
         "--test-trace-sample", "--num-test-inputs", "5"]
    )  # fmt: skip
    assert sampled["sessions"] == 5 and len(sampled["per_session_qoe"]["bola"]) == 5
