"""Where a run's time goes (mavswarm.deploy.cpu): /proc read as proc(5) lays it out, rates from the first and the
last sample, the figures per kind of process — on an injected reader and a /proc tree written here."""

import os

import pytest

from mavswarm.deploy.cpu import TICKS, CpuSampler, read_cpu, read_wakeups, summary_line


def test_read_proc_takes_utime_stime_after_the_command_and_sums_every_threads_switches(tmp_path):
    pid = 4242
    d = tmp_path / str(pid)
    (d / "task" / "1").mkdir(parents=True)
    (d / "task" / "2").mkdir()
    # a command name with spaces and a parenthesis in it; utime 250, stime 50 ticks (fields 14 and 15)
    fields = ["S", "1", "1", "1", "0", "-1", "0", "0", "0", "0", "0", "250", "50", "0", "0", "20", "0", "3"]
    (d / "stat").write_text(f"{pid} (mavswarm w) rld) " + " ".join(fields) + "\n")
    (d / "task" / "1" / "status").write_text("Name:\tx\nvoluntary_ctxt_switches:\t7\nnonvoluntary_ctxt_switches:\t3\n")
    (d / "task" / "2" / "status").write_text("Name:\ty\nvoluntary_ctxt_switches:\t5\n")
    assert read_cpu(pid, tmp_path) == pytest.approx(300 / TICKS) and read_wakeups(pid, tmp_path) == 12
    assert read_cpu(4343, tmp_path) is None and read_wakeups(4343, tmp_path) is None  # gone


def test_read_proc_of_this_process():
    assert read_cpu(os.getpid()) > 0 and read_wakeups(os.getpid()) >= 0


def test_rates_and_figures_per_kind_of_process():
    """Two samples 10 s of sim apart (5 s of wall: rtf 2): CPU over sim time, wake-ups over wall time."""
    now = {"world": (1.0, 100), "router": (0.5, 1000), "agent0": (0.2, 10), "agent1": (0.4, 30), "agent-server": (0.1, 0)}
    s = CpuSampler(cpu_reader=lambda pid: now[pid][0], wake_reader=lambda pid: now[pid][1], cpu_period_s=2.0, wake_period_s=2.0)
    pids = {k: k for k in now}
    s.maybe_sample(0.0, None, pids)  # no sim time yet: nothing
    s.maybe_sample(0.0, 1.0, pids)
    s.maybe_sample(1.0, 3.0, pids)  # within the period: skipped
    now = {"world": (4.0, 600), "router": (2.0, 6000), "agent0": (0.7, 60), "agent1": (1.4, 130), "agent-server": (0.1, 0)}
    s.maybe_sample(5.0, 11.0, pids)
    m = s.metrics(cores=2)
    c, w = m["cpu_s_per_sim_s"], m["wakeups_per_s"]
    assert c["world"] == 0.3 and c["router"] == 0.15 and c["agent-server"] == 0.0
    assert c["agents_sum"] == 0.15 and c["agents_median"] == 0.075 and c["agents_max"] == 0.1
    assert c["total"] == 0.6 and m["rtf_cpu_bound"] == round(2 / 0.6, 3) and m["cpu_cores"] == 2
    assert w["world"] == 100.0 and w["router"] == 1000.0 and w["agents_median"] == 15.0 and w["agents_max"] == 20.0
    line = summary_line(m)
    assert "world 0.300" in line and "agents 0.150 (median 0.0750, max 0.1000)" in line and "rtf <= 2 cores / 0.600 = 3.333" in line


def test_a_process_sampled_once_or_a_run_without_samples_gives_nothing():
    s = CpuSampler(cpu_reader=lambda pid: 1.0, wake_reader=lambda pid: 1)
    assert s.metrics() == {} and summary_line({}) is None
    s.maybe_sample(0.0, 1.0, {"world": 1})
    assert s.metrics() == {}


def test_the_runs_end_is_sampled_whatever_the_period():
    """A run shorter than the period: its start and its end (forced) still give each process two samples."""
    cpu = {"world": 1.0}
    s = CpuSampler(cpu_reader=lambda pid: cpu[pid], wake_reader=lambda pid: 0, cpu_period_s=2.0)
    s.maybe_sample(0.0, 0.5, {"world": "world"})
    cpu["world"] = 1.5
    s.maybe_sample(0.8, 3.0, {"world": "world"})  # within the period
    assert s.metrics() == {}
    s.maybe_sample(0.8, 3.0, {"world": "world"}, force=True)
    assert s.metrics(cores=1)["cpu_s_per_sim_s"]["world"] == 0.2


def test_a_pass_that_cost_much_waits_until_its_cost_is_within_the_budget():
    """Each kind of read waits after a pass until the pass was at most ``budget`` of a core: on an injected
    cost clock a wake-up read costs 10 ms and a CPU read 1 ms, so with 10 processes and a budget of 1 % the
    wake-ups are read again after 10 s, the CPU after 1 s; the run's end is read whatever is due."""
    spent = [0.0]

    def cpu_read(pid):
        spent[0] += 0.001
        return float(len(passes["cpu"]))

    def wake_read(pid):
        spent[0] += 0.010
        return len(passes["wake"])

    passes = {"cpu": [], "wake": []}
    s = CpuSampler(cpu_reader=cpu_read, wake_reader=wake_read, cpu_period_s=0.25, wake_period_s=0.5, budget=0.01,
                   cost_clock=lambda: spent[0])
    pids = {f"agent{i}": i for i in range(10)}
    for wall in (0.0, 0.5, 0.99, 1.01, 5.0, 5.5, 9.99, 10.01):
        before = (s.cpu_due, s.wake_due)
        s.maybe_sample(wall, 2.0 * wall, pids)
        passes["cpu"] += [wall] if s.cpu_due != before[0] else []
        passes["wake"] += [wall] if s.wake_due != before[1] else []
    assert passes["cpu"] == [0.0, 1.01, 5.0, 9.99] and passes["wake"] == [0.0, 10.01]
    s.maybe_sample(10.6, 21.2, pids, force=True)
    assert s.cpu[1]["agent0"].wall_s == 10.6 and s.wake[1]["agent0"].wall_s == 10.6


def test_memory_is_sampled_within_the_budget_and_once_past_half_the_flight():
    """PSS reads are dear (smaps_rollup walks every mapping): after a pass the next waits until the pass is
    within the budget (here 4 reads of 50 ms at 1 %: 20 s), but the first moment the flight is past half its
    duration is sampled whatever is due, so a short run's figure comes from inside its flight."""
    from types import SimpleNamespace

    from mavswarm.deploy.launcher import MemorySampler

    spent, pss = [0.0], {1: 10.0, 2: 11.0, 3: 12.0, 4: 50.0}

    def read(pid):
        spent[0] += 0.05
        return pss[pid]

    m = MemorySampler(budget=0.01, cost_clock=lambda: spent[0], reader=read)
    agents = [SimpleNamespace(proc=SimpleNamespace(pid=p)) for p in (1, 2, 3)]
    m.maybe_sample(0.0, agents, {"world": 4})
    assert m.agents == [10.0, 11.0, 12.0] and m.due == pytest.approx(20.0)
    pss[1] = 13.0
    m.maybe_sample(10.0, agents, {"world": 4})  # not due
    assert m.agents[0] == 10.0
    m.maybe_sample(12.0, agents, {"world": 4}, halfway=True)  # half the flight: taken
    assert m.agents[0] == 13.0 and m.due == pytest.approx(32.0)
    pss[1] = 14.0
    m.maybe_sample(13.0, agents, {"world": 4}, halfway=True)  # halfway only once
    assert m.agents[0] == 13.0
    m.maybe_sample(32.1, agents, {"world": 4}, halfway=True)
    assert m.agents[0] == 14.0
    assert m.metrics()["agent_pss_mb_max"] == 14.0 and m.metrics()["processes_pss_mb"] == {"world": 50.0}


def test_a_short_flight_is_read_inside_it_past_half_and_nine_tenths_of_its_duration():
    """Its processes may be gone when the run's end is read: past 50 % and 90 % of the flight's sim duration
    both kinds are read whatever their period (once each mark; a jump over both reads once)."""
    reads = []
    s = CpuSampler(cpu_reader=lambda pid: reads.append(pid) or 1.0, wake_reader=lambda pid: 1, cpu_period_s=100.0,
                   wake_period_s=100.0, duration_s=10.0)
    for wall, sim in ((0.0, 0.1), (1.0, 4.9), (1.1, 5.0), (1.2, 6.0), (2.0, 9.5), (2.1, 9.9)):
        s.maybe_sample(wall, sim, {"world": "world"})
    assert len(reads) == 3 and s.cpu[1]["world"].sim_s == 9.5 and s.wake[1]["world"].sim_s == 9.5
    t = CpuSampler(cpu_reader=lambda pid: 1.0, wake_reader=lambda pid: 1, cpu_period_s=100.0, wake_period_s=100.0, duration_s=10.0)
    t.maybe_sample(0.0, 0.1, {"world": "world"})
    t.maybe_sample(1.0, 9.6, {"world": "world"})
    assert t.marks_passed == 2 and t.cpu[1]["world"].sim_s == 9.6
