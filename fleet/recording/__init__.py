"""Recording the fleet to MCAP and reading it back: the layout, the sink, the recorder,
the agents' tick logs, the reader, replay, the bit-for-bit replay check and the run summary.

May import `fleet.net`, `fleet.report`, `fleet.control`, `fleet.analysis`, `fleet.config`.
"""
