"""The workstation demo, ``cueflow demo``: the embedded default in one process (emulated arm,
simulator, policy server and the bridge), no hardware, no network.

``cli`` runs it and writes the run folder; ``world`` builds the seeded scene and the emulator
whose joints are the sim arm's; ``sim_cameras`` renders the policy's views and judges the task by
the simulator's rules; ``artifacts`` draws the run folder's pictures. Workstation side: it
imports the simulator, System 2 and the policy.
"""
