"""A worker thread that takes one item at a time and outlives any item that fails.

The planner and describer nodes hand their slow work (inference) to such a worker, so that the
ROS executor keeps delivering messages while a plan or a description runs.
"""

import threading


class WorkerThread:
    """Run ``handle(item)`` for every item ``next_item()`` returns, until ``stop()``.

    Subclasses define ``next_item()`` (return None after a short wait when there is nothing to
    do), ``handle(item)`` and ``on_error(item, exc)`` (called for an exception of ``handle``
    unless the worker is stopping), and may define ``item_done(item)`` (called after every item).
    """

    name = 'worker'

    def __init__(self):
        self.stopped = threading.Event()
        self.thread = None

    def start(self):
        """Start the worker thread."""
        self.thread = threading.Thread(target=self.run, name=self.name, daemon=True)
        self.thread.start()

    def stop(self, timeout_s=5.0):
        """Ask the worker to stop and wait for it (an item in progress finishes first)."""
        self.stopped.set()
        if self.thread is not None:
            self.thread.join(timeout_s)

    def run(self):
        """Handle items until stopped."""
        while not self.stopped.is_set():
            item = self.next_item()
            if item is None:
                continue
            try:
                self.handle(item)
            except Exception as e:  # the worker must outlive any item
                if not self.stopped.is_set():
                    self.on_error(item, e)
            finally:
                self.item_done(item)

    def item_done(self, item):
        """Do nothing by default; called after each item, handled or failed."""
