"""What every process shares, below the daemons and above the protocol.

The Zenoh session and its configuration (:mod:`runtime.zenoh_config`), the Rerun sink behind a
small observer interface (:mod:`runtime.rerun_sink`), malloc tuning (:mod:`runtime.malloc`),
logging, stop handling and thread limits (:mod:`runtime.process`). No control law and no
cryptography: it imports only :mod:`protocol` and third-party packages, and nothing in
``agent_client``, ``edge_server``, ``sim`` or ``heform`` (pyproject.toml's import-linter
contracts check this).
"""
