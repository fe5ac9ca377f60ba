# The cooperative-transport task for BenchMARL (cotransport_env.benchmarl.CoTransportTask).
# Every TransportConfig keyword, at its default (null: derived, e.g. contact_directions from
# n_robots and dim, the scenario knobs from `scenario`); see docs/reference.md. Unknown keys
# are refused (TypeError naming them), bad values raise ValueError.
n_robots: 3
dim: 2
robot_radius: 0.2
object_radius: 0.6
contact_gain: 30.0
contact_directions: null
control_dt: 0.05
physics_dt: null
max_robot_speed: 3.0
episode_seconds: 20.0
# a name of cotransport_env.commands.COMMANDS, or a command record (VelocityCommand.to_record)
command: circle
start: random
start_position_noise: 0.1
start_velocity_noise: 0.1
max_separation: 3.0
max_object_speed: 10.0
lost_contact_seconds: 5.0
tracking_tolerance: 0.1
action_penalty: 0.0
penetration_penalty: 0.0
termination_penalty: 1.0
# observation options (each agent its own rows; the others' with observe_others)
observe_last_actions: 0
observe_robot_velocity: false
# a name of cotransport_env.task.SCENARIO_NAMES; the knobs below default to its values
scenario: nominal
contact_gain_scale: null
speed_limit_scale: null
position_noise: null
velocity_noise: null
action_delay: null
object_drag: null
disturbance_force: null
disturbance_period: null
robot_failure: null
failure_window: null

# Not TransportConfig fields:
# add the other robots' p_j - p_o to each robot's observation (as the PettingZoo env)
observe_others: false
# "numba", "numpy" or null (numba where it covers the config)
backend: null
# the learner's reward is the env's times this (evaluations through our envs are unscaled)
reward_scale: 1.0
