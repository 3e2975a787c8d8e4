"""The fleet's wire: the Bus over a Zenoh session, the State/diag/survey messages and
their key expressions, clock sync between robots, the link survey, the router, and a
bound on the bytes a server's sockets hold unsent (for the live view).

May import `fleet.security`, `fleet.analysis`, `fleet.config`, `fleet.errors`.
"""
