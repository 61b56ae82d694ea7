"""Starting mavswarm's processes: the router, and the launcher behind ``mavswarm run``."""
