"""The network contract every piece names things by: roles, variable names and their grammar, record keys,
and the version of the FMUs' resource files.

Plain Python without imports: the builder copies this file into every pythonfmu FMU (as
``masfdi_contract.py``), where the slave scripts declare their variables with these functions, and
masfdi.network, the builder, the engines and the evaluation name them with the same functions. So a
name is written once; the builder checks the FMUs it wrote against ``VARIABLES``
(masfdi.network.check_fmu_variables, check_connections).
"""

# The resource files (resources/<role>.json) a slave reads; a slave refuses another version.
RESOURCE_FORMAT = "masfdi-resource/1"
ROLES = ("stimulus", "plant", "observer")


def component(agent, role):
    """The instance (and FMU file stem) of one agent's role: ``agent3_observer``."""
    return f"agent{int(agent)}_{role}"


def element(variable, *index):
    """The FMI structured name of a vector element, 1-based: ``y[2]``. masfdi's FMUs declare vectors only:
    a comma in a name (FMI's ``a[1,3]``) splits the CSV header of tools that do not quote it (Ecos 0.7.2)."""
    return f"{variable}[{','.join(str(int(k)) for k in index)}]"


# Vectors declared once per fault episode e (1-based): ``fault_amplitude_2[k]``, channel k of episode 2.
EPISODE_VECTORS = ("fault_amplitude",)


def episode(variable, e):
    """The vector of one fault episode: ``fault_amplitude_2``."""
    return f"{variable}_{int(e)}"


def split_episode(stem):
    """``(vector, episode)`` of an episode's vector (``fault_amplitude_2`` -> ``("fault_amplitude", 2)``), else
    ``(stem, None)``."""
    head, _, tail = stem.rpartition("_")
    if head in EPISODE_VECTORS and tail.isdigit():
        return head, int(tail)
    return stem, None


def renamed(name):
    """The name that replaced an old one (``fault_amplitude[e,k]`` -> ``fault_amplitude_e[k]``), else None."""
    for vector in EPISODE_VECTORS:
        if name.startswith(vector + "[") and name.endswith("]"):
            index = name[len(vector) + 1:-1].split(",")
            if len(index) == 2 and all(k.strip().isdigit() for k in index):
                return element(episode(vector, int(index[0])), int(index[1]))
    return None


def unknown_variable(name):
    """What to say of a variable an FMU does not have: its new name, where it was renamed."""
    new = renamed(name)
    return "no such variable" + (f" (renamed: {new})" if new else "")


def member(variable, agent):
    """An observer's input vector that comes from one member of its neighbourhood: ``y2``, ``u2``, ``flags2``."""
    return f"{variable}{int(agent)}"


def key(instance, variable):
    """The key of a recorded output (a Results signal, a results.csv column): ``agent1_observer.J[2]``."""
    return f"{instance}.{variable}"


def split_member(name):
    """``(vector, agent)`` of an observer's per-member input (``flags2[1]`` -> ``("flags", 2)``), else
    ``(vector, None)``."""
    stem = name.split("[", 1)[0]
    if split_episode(stem)[1] is not None:
        return stem, None
    digits = len(stem) - len(stem.rstrip("0123456789"))
    if digits and stem[:-digits] in MEMBER_INPUTS:
        return stem[:-digits], int(stem[-digits:])
    return stem, None


def base_name(name):
    """The vector a variable belongs to, with a member's id replaced by ``{j}`` (``y2[1]`` -> ``y{j}``) and an
    episode's by ``{e}`` (``fault_amplitude_2[1]`` -> ``fault_amplitude_{e}``)."""
    vector, e = split_episode(name.split("[", 1)[0])
    if e is not None:
        return vector + "_{e}"
    vector, agent = split_member(name)
    return vector if agent is None else vector + "{j}"


MEMBER_INPUTS = ("y", "u", "flags")

# What each role declares, by vector: its causality and FMI type.
VARIABLES = {
    "stimulus": {
        "u": ("output", "Real"), "f": ("output", "Real"),
        # for a plant FMU of the user's: the disturbance it gets, and the sum of channels each of its inputs gets
        "d": ("output", "Real"), "plant_input": ("output", "Real"),
        # ... and under a controller FMU of the user's, its u, which the stimulus relays as u into plant_input
        "u_in": ("input", "Real"),
        "u_amplitude": ("parameter", "Real"), "fault_start": ("parameter", "Real"),
        # the operating input's one step (u_step_time <= 0: none): u = u_step_amplitude from u_step_time on
        "u_step_time": ("parameter", "Real"), "u_step_amplitude": ("parameter", "Real"),
        "fault_stop": ("parameter", "Real"), "fault_amplitude_{e}": ("parameter", "Real"),
        "noise_power": ("parameter", "Real"), "noise_correlation_time": ("parameter", "Real"),
        "noise_seed": ("parameter", "Integer"),
    },
    "plant": {
        "u": ("input", "Real"), "f": ("input", "Real"), "d": ("input", "Real"),
        "y": ("output", "Real"), "x": ("output", "Real"),
        "x0": ("parameter", "Real"), "internal_noise": ("parameter", "Boolean"),
        "noise_power": ("parameter", "Real"), "noise_correlation_time": ("parameter", "Real"),
        "noise_seed": ("parameter", "Integer"),
    },
    "observer": {
        "y{j}": ("input", "Real"), "u{j}": ("input", "Real"), "flags{j}": ("input", "Real"),
        "xhat": ("output", "Real"), "r": ("output", "Real"), "J": ("output", "Real"), "flag": ("output", "Real"),
        "decision": ("output", "Integer"),
        "J_th": ("parameter", "Real"), "window": ("parameter", "Real"), "t_skip": ("parameter", "Real"),
        "confirm_time": ("parameter", "Real"), "max_mismatched_blocks": ("parameter", "Integer"),
        "decision_rule": ("parameter", "Integer"), "xhat0": ("parameter", "Real"),
        # what model error leaves in the fault-free residual: its offset model, removed, and an adaptive threshold
        "offset_gain": ("parameter", "Real"), "threshold_slope": ("parameter", "Real"),
    },
    # masfdi augment's fault injection on the wire from a user's controller to an agent's plant
    "injector": {
        "u_in": ("input", "Real"), "u_out": ("output", "Real"), "u_pass": ("output", "Real"),
        "fault_start": ("parameter", "Real"), "fault_stop": ("parameter", "Real"),
        "fault_amplitude_{e}": ("parameter", "Real"),
        "noise_power": ("parameter", "Real"), "noise_correlation_time": ("parameter", "Real"),
        "noise_seed": ("parameter", "Integer"),
    },
}
