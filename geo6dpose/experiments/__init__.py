"""The paper's experiment grid: what each table runs (specs), a plan as a task graph (tasks), the
serial and Ray executors (grid, ray_grid). Its records are rendered by :mod:`geo6dpose.report`."""
