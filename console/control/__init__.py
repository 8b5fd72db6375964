"""The robot's control process (multiprocessing, spawn): it alone touches the robot.

It owns the robot (simulated or GRBL) behind hardware.safety's layer, and for the simulator the environment
too: it steps the physics and publishes the rendered frames.

    GUI --MoveRequest/CancelMoves/NewEpisode/ResetStop/Shutdown--> command queue (bounded) --> control loop
    GUI --STOP--> shared flag (+ the time it was set) --> stop watcher thread + every tick
    control loop --ControlStatus/StopAck/WorkerEvent--> status / event queues --> GUI
    control loop --FrameMsg--> frame queue (bounded, stale frames dropped) --> inference worker

Modules: config (ControlConfig), channels (the queues and flags shared with the other processes),
plant (what every plant reports per tick), sim_plant (the MuJoCo simulator and its fluoroscope),
grbl_plant (the real robot), loop (the tick loop and the process entry `control_main`).
"""
