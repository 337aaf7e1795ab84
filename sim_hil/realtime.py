"""The real-time runner's scheduling: the priority it asks for, and the line it prints
when it fell behind wall time (``sim_hil.runner.Emulator.start``, ``pupper sim serve``)."""
import os

FIFO_PRIORITY = 10          # SCHED_FIFO priority asked for by the real-time thread
NICE_STEPS = (-10, -5, -1)  # nice values tried, best first, when SCHED_FIFO is refused


def raise_priority(pids=(0,), fifo_priority=FIFO_PRIORITY, nice_steps=NICE_STEPS):
    """Give the threads/processes ``pids`` (0: the calling thread; Linux schedules threads
    one by one) the best scheduling priority permitted: SCHED_FIFO at ``fifo_priority``,
    else the lowest of ``nice_steps`` allowed. Never raises.

    Returns {"policy": "SCHED_FIFO" | "nice" | "normal", "priority" (FIFO) or "nice",
    "ok": bool, "note": text for a user}. Needs CAP_SYS_NICE or an rtprio/nice limit
    (``ulimit -r`` / ``-e``, /etc/security/limits.conf); without them it says so.
    """
    pids = list(pids)
    refused = []
    fifo = getattr(os, "SCHED_FIFO", None)
    if fifo is not None and hasattr(os, "sched_setscheduler"):
        try:
            prio = min(int(fifo_priority), os.sched_get_priority_max(fifo))
            done = []
            try:
                for pid in pids:
                    os.sched_setscheduler(pid, fifo, os.sched_param(prio))
                    done.append(pid)
            except OSError:
                for pid in done:    # all or none: back to the normal policy
                    try:
                        os.sched_setscheduler(pid, os.SCHED_OTHER, os.sched_param(0))
                    except OSError:
                        pass
                raise
            return {"policy": "SCHED_FIFO", "priority": prio, "ok": True,
                    "note": "real-time priority: SCHED_FIFO %d" % prio}
        except OSError as e:
            refused.append("SCHED_FIFO %d: %s" % (fifo_priority, e.strerror or e))
    else:
        refused.append("SCHED_FIFO: not available here")
    if hasattr(os, "setpriority"):
        err = None
        for nice in sorted(nice_steps):
            try:
                for pid in pids:
                    if os.getpriority(os.PRIO_PROCESS, pid) > nice:
                        os.setpriority(os.PRIO_PROCESS, pid, nice)
                got = os.getpriority(os.PRIO_PROCESS, pids[0]) if pids else nice
                return {"policy": "nice", "nice": got, "ok": True,
                        "note": "scheduling priority: nice %d (SCHED_FIFO refused: %s)"
                                % (got, "; ".join(refused))}
            except OSError as e:
                err = e
        refused.append("nice %d..%d: %s" % (min(nice_steps), max(nice_steps),
                                             err.strerror or err) if err
                       else "nice: no value to try")
    return {"policy": "normal", "ok": False,
            "note": "could not raise the scheduling priority (%s): ticks will be late or "
                    "missed when other processes load the CPU; allow it with CAP_SYS_NICE "
                    "or an rtprio limit (ulimit -r)" % "; ".join(refused)}


def lag_report(stats, previous_missed=0):
    """A line for a user when the real-time runner missed ticks since ``previous_missed``
    (``realtime_stats()`` as ``stats``), else None."""
    missed = stats.get("missed_ticks") or 0
    if missed <= previous_missed:
        return None
    ticks = stats.get("ticks") or 0
    return ("simulated time is %.1f ms behind wall time: %d tick(s) missed (%d of %d since "
            "the start, %.1f %%), the emulator did not get the CPU in time (machine "
            "overloaded?)" % (stats.get("behind_ms") or 0.0, missed - previous_missed, missed,
                              ticks + missed, 100.0 * missed / max(1, ticks + missed)))
