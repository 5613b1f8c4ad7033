"""A plain-Python, float64, event-driven reference of ``envs.load_balance``.

This is the classic way to simulate a set of FIFO servers, written to be clear and obviously
right rather than fast: a heap of events (job arrivals and job completions), servers holding a
FIFO queue of job objects, the job at the head of a queue in service at the server's rate (a
job of size ``s`` takes ``s / rate``; no preemption, no rounding), and continuous time advanced
from one event to the next while integrating the number of jobs in the system. It shares no
code and no trick with the JAX env (which books each job's completion in advance and never keeps
a queue), so agreement between the two is evidence that both are right.

Conventions, the same as the JAX env's (``envs.load_balance`` and the interface of
``envs.base``):

- A decision is taken at each arrival: ``step(action)`` sends the arriving job to server
  ``action``, then runs the events up to the next arrival. Its reward is minus the integral of
  the number of jobs in the system over that time; the step of the last job runs until the
  system is empty, so an episode's return is ``-sum_j (completion_j - arrival_j)``.
- Ties: events at equal times run completions first, so a job finishing exactly when the next
  one arrives has left before that arrival (and before it is observed). A zero-size job
  finishes the moment it arrives (if its server is idle).
- ``observation()`` is ``(size of the arriving job, work left at each server)``, work in size
  units; ``queue_lengths()`` counts the jobs at each server, queued plus in service. After the
  episode the system is empty: the observation keeps the last job's size and shows no work.
- ``step`` after ``done`` returns reward 0 and ``done=True`` and changes nothing.

The heuristics at the bottom are plain-Python versions of ``envs.heuristics``: argmin of a
per-server cost, ties going to the faster server, then to the lower index.
"""

from __future__ import annotations

import heapq
import itertools
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

# Event kinds; at equal times the smaller kind runs first (completions before arrivals).
COMPLETION = 0
ARRIVAL = 1


@dataclass
class Job:
    index: int
    arrival: float
    size: float
    server: int = -1
    start: float | None = None  # when its service began
    completion: float | None = None  # set by its completion event


@dataclass
class Server:
    rate: float
    queue: deque[Job] = field(default_factory=deque)  # queue[0] is in service
    free_at: float = float("-inf")  # when the jobs assigned so far will all be done

    def work_left(self, now: float) -> float:
        """Work (size units) still to do at time ``now``: the rest of the job in service plus
        the sizes of the waiting jobs."""
        if not self.queue:
            return 0.0
        head = self.queue[0]
        done_so_far = (now - head.start) * self.rate
        rest = max(head.size - done_so_far, 0.0)
        return rest + sum(job.size for job in list(self.queue)[1:])


class LoadBalanceReference:
    """One episode over a fixed list of jobs (absolute, non-decreasing arrival times)."""

    def __init__(
        self,
        service_rates: Sequence[float],
        arrival_time: Sequence[float],
        job_size: Sequence[float],
    ):
        self.servers = [Server(float(r)) for r in service_rates]
        self.jobs = [
            Job(i, float(a), float(s))
            for i, (a, s) in enumerate(zip(arrival_time, job_size, strict=True))
        ]
        if not self.servers or not self.jobs:
            raise ValueError("need at least one server and one job")
        if any(s.rate <= 0 for s in self.servers):
            raise ValueError("service rates must be > 0")
        if any(b.arrival < a.arrival for a, b in itertools.pairwise(self.jobs)):
            raise ValueError("arrival times must be non-decreasing")
        if any(job.size < 0 for job in self.jobs):
            raise ValueError("job sizes must be >= 0")
        self.now = self.jobs[0].arrival
        self.current: Job | None = None  # the job waiting for a decision
        self.done = False
        self._events: list[tuple[float, int, int, Job]] = []
        self._tiebreak = itertools.count()  # keeps the heap order stable among equal keys
        self._push(self.jobs[0].arrival, ARRIVAL, self.jobs[0])
        self._run_until_arrival()  # pops the first arrival (no time passes)

    # --- the event loop -----------------------------------------------------------------------
    def _push(self, time: float, kind: int, job: Job) -> None:
        heapq.heappush(self._events, (time, kind, next(self._tiebreak), job))

    def _jobs_in_system(self) -> int:
        return sum(len(s.queue) for s in self.servers)

    def _start_service(self, server: Server, job: Job) -> None:
        job.start = self.now
        self._push(self.now + job.size / server.rate, COMPLETION, job)

    def _run_until_arrival(self) -> float:
        """Run events until the next arrival is popped (it becomes ``self.current``) or, if no
        arrival is left, until the system is empty. Returns the integral over time of the
        number of jobs in the system."""
        area = 0.0
        while self._events:
            time, kind, _, job = heapq.heappop(self._events)
            area += self._jobs_in_system() * (time - self.now)
            self.now = time
            if kind == ARRIVAL:
                self.current = job
                return area
            server = self.servers[job.server]
            assert server.queue[0] is job, "FIFO: the job in service completes first"
            server.queue.popleft()
            job.completion = time
            if server.queue:
                self._start_service(server, server.queue[0])
        self.current = None
        return area

    # --- the environment interface -----------------------------------------------------------
    @property
    def num_servers(self) -> int:
        return len(self.servers)

    @property
    def job_index(self) -> int:
        """Index of the job awaiting a decision (the last job once the episode is over)."""
        return self.current.index if self.current is not None else len(self.jobs) - 1

    def observation(self) -> list[float]:
        size = self.jobs[self.job_index].size
        return [size] + [s.work_left(self.now) for s in self.servers]

    def queue_lengths(self) -> list[int]:
        return [len(s.queue) for s in self.servers]

    def step(self, action: int) -> tuple[float, bool, dict]:
        if self.done:
            return 0.0, True, {"job": self.job_index, "completion_time": 0.0}
        if not 0 <= action < self.num_servers:
            raise ValueError(f"action {action} is not a server index in [0, {self.num_servers})")
        job = self.current
        server = self.servers[action]
        job.server = action
        # The job's completion time, known at once under FIFO without preemption (Lindley's
        # recursion: it starts when the server's earlier jobs are done, or now if it is idle).
        # The event loop finds the same time on its own; tests compare the two.
        expected_completion = max(server.free_at, self.now) + job.size / server.rate
        server.free_at = expected_completion
        server.queue.append(job)
        if len(server.queue) == 1:
            self._start_service(server, job)
        if job.index + 1 < len(self.jobs):
            nxt = self.jobs[job.index + 1]
            self._push(nxt.arrival, ARRIVAL, nxt)
        area = self._run_until_arrival()
        self.done = self.current is None
        return -area, self.done, {"job": job.index, "completion_time": expected_completion}

    def completion_times(self) -> list[float | None]:
        """Completion time of each job, as its completion event found it (None if not yet)."""
        return [job.completion for job in self.jobs]


def rollout(
    service_rates: Sequence[float],
    arrival_time: Sequence[float],
    job_size: Sequence[float],
    policy: Callable[[LoadBalanceReference], int],
) -> tuple[list[float], list[int], LoadBalanceReference]:
    """Run one whole episode under ``policy(sim) -> action``; returns (rewards, actions, sim)."""
    sim = LoadBalanceReference(service_rates, arrival_time, job_size)
    rewards, actions = [], []
    while not sim.done:
        a = policy(sim)
        r, _, _ = sim.step(a)
        rewards.append(r)
        actions.append(a)
    return rewards, actions, sim


# --- heuristics (plain-Python versions of envs.heuristics) -------------------------------------
def argmin_prefer_fast(cost: Sequence[float], rates: Sequence[float]) -> int:
    """Index of the smallest cost; ties go to the faster server, then to the lower index."""
    best = min(cost)
    candidates = [i for i, c in enumerate(cost) if c == best]
    fastest = max(rates[i] for i in candidates)
    return min(i for i in candidates if rates[i] == fastest)


def _rates(sim: LoadBalanceReference) -> list[float]:
    return [s.rate for s in sim.servers]


def finish_costs(sim: LoadBalanceReference) -> list[float]:
    size, *work = sim.observation()
    return [(w + size) / r for w, r in zip(work, _rates(sim), strict=True)]


def earliest_finish(sim: LoadBalanceReference) -> int:
    return argmin_prefer_fast(finish_costs(sim), _rates(sim))


def least_work_left(sim: LoadBalanceReference) -> int:
    return argmin_prefer_fast(sim.observation()[1:], _rates(sim))


def join_shortest_queue(sim: LoadBalanceReference) -> int:
    return argmin_prefer_fast(sim.queue_lengths(), _rates(sim))


def round_robin(sim: LoadBalanceReference) -> int:
    return sim.job_index % sim.num_servers


HEURISTICS: dict[str, Callable[[LoadBalanceReference], int]] = {
    "earliest_finish": earliest_finish,
    "least_work_left": least_work_left,
    "join_shortest_queue": join_shortest_queue,
    "round_robin": round_robin,
}

# The cost each heuristic minimises (for telling near-ties apart in tests); None: no cost.
HEURISTIC_COSTS: dict[str, Callable[[LoadBalanceReference], Sequence[float]] | None] = {
    "earliest_finish": finish_costs,
    "least_work_left": lambda sim: sim.observation()[1:],
    "join_shortest_queue": LoadBalanceReference.queue_lengths,
    "round_robin": None,
}
