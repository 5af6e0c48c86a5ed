"""The soup build: manifest ──► shards, soup.json, report.md (``pipelines/build_soup.py`` runs it).

    plan ──► statistics pass ──► skip policy ──► shard assignment ──► write pass ──► skip policy ──► outputs
    (driver)  (tasks, merged in     (driver)        (driver)           (tasks)       (again: the write
               plan order;                                             (frames)       pass's own skips)
               no pixels)

One module per stage, in the order of the data path:

    plan.py          BuildOptions, BuildTask, BuildContext, BuildError; plan_tasks: one task per ReadSlice
    reading.py       a task's source, opened once per worker process; the step fields an entry reads
    stats_pass.py    stats_task: a slice's RunningStats, kept episodes and skips (reads no pixels)
    tally.py         DatasetTally: a dataset's statistics parts merged in plan order, then its write
                     records; check_skips, the skip policy
    write_pass.py    assign_shards (a WritePlan per task), write_task: shards + a completion record
    frames.py        the write pass's frame check and JPEG encode
    output.py        the output folder: what the build owns, stale and temporary files, atomic JSON
    executors.py     the Executor protocol, LocalExecutor, in_order
    ray_executor.py  Ray: connect or start, resource check, RayExecutor, a local Ray's watchdog
    driver.py        run_build: the stages in order on any Executor; soup.json, statistics files
    report.py        report.md and plots/

Stages are plain functions (no Ray outside ``ray_executor``); docs/build_soup.md describes each.
Nothing is imported here: the watchdog process imports ``ray_executor`` with the standard library only.
"""
