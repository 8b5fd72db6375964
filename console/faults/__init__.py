"""The fault suite: each fault injected into a running console, and what happened to the robot and the operator.

    python -m console.faults [--faults NAME,...] [--json FILE]

Per fault: how long until the robot was still, how far it moved after the fault, what the operator was
shown, and whether the recording kept every frame from before the fault (docs/results.md has the table).
"""
