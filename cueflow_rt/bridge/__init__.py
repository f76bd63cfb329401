"""The robot process, ``cueflow bridge``: one task on an arm against a policy server.

``cli`` parses the command; ``server_check`` decides what is refused at connect; ``cameras``
captures the views; ``observation_loop`` asks the server and fills the chunk queue;
``policy_link`` holds the link's reconnection backoff and the tick's stall guard, and
``websocket_link`` puts the websocket client behind it; ``motion`` plans the return to the
waiting pose; ``runner`` and ``session`` own the threads and the wiring; ``errors`` the typed
failures. ``staging`` is the mobile-base sequence that runs inside this process.

Robot side: no torch, no policy, steering, System 2 or simulator (pyproject's import contract).
The one way in to the simulator, ``cueflow bridge --cameras sim``, imports
:mod:`cueflow_rt.demo.world` on that path only.
"""
