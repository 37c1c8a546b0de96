"""`swarm view`: a page on 127.0.0.1 that shows a running swarm (over Zenoh, read-only unless given the run's admin
token) or a finished run from its directory (with a time slider). See docs/view.md."""
