"""Mobile-base staging inside the bridge process: grasp, stow for transport, wait for the drive,
re-ground, place (docs/staging.md).

``sequencer`` is the state machine; ``grasp`` detects the grasp from the gripper's feedback;
``stow`` plans the checked move to the holding pose; ``ports`` are the Protocols it drives (and
a simulated base); ``driver`` runs the sequencer on the bridge's 200 Hz tick.
"""
