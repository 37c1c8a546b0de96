"""`python -m bench.view`: what a viewer costs the swarm, and how often its page updates.

Realtime Example 2 (5 followers, simulated MAVLink vehicles) through `swarm up`, in turn without a viewer
(``none``), with `swarm up --view` and no browser (``view``: the view process alone) and with `--view` plus a
headless Chromium that has the page open for the whole run (``browser``: the browser's CPU counts too), ``--runs``
rounds. Per run: the swarm's missed MPC deadlines (``summary.json: realtime``) over its
decisions (log.csv's rows + missed), the followers' MPC wall p99, and with a viewer the page's update rate (its own
``#updates`` counter, data updates per second, read once a second from t = 0 on) and the view process's CPU.
Needs Chromium (``apt-get install -y chromium``) and playwright's Python client (the test extra).
"""
