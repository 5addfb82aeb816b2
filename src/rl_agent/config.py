"""The agent's configuration: the ``[agent]`` section of lab.toml, env ``TANKLAB_AGENT_*``, flags.

The paper's table gives critic learning rate 0.002, polyak 0.995, batch 256, replay 10,000 and
target noise 0.2; the defaults that depart from it (actor learning rate, gamma, policy delay,
n-step returns, relative gains, exploration between episodes) say so where they are declared.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from hc900 import paper_start
from loopmath.model import LoopModel
from rl_agent.rewards import DU2_WEIGHT, PAPER_DU2_WEIGHT

RewardName = Literal["abs_du2", "sq_du2", "hybrid", "hybrid_du2"]


class GainBounds(BaseModel):
    """Gains outside these are never written to the PLC (the last good ones stay)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    kp: tuple[float, float] = Field(default=(0.1, 20.0), description="kp range, % per %")
    ki: tuple[float, float] = Field(default=(0.0, 0.5), description="ki range, 1/s")
    kd: tuple[float, float] = Field(default=(0.0, 20.0), description="kd range, s")


# Gains a pretrained agent may write by default: wide enough for the best PID of every member of
# the family (twotank.family; the held-out best PIDs reach kp 45, ki 1.7 1/s and kd 276 s).
WIDE_BOUNDS = GainBounds(kp=(0.05, 100.0), ki=(0.0, 5.0), kd=(0.0, 300.0))


# The level loop's model for the stability check: the virtual rig's, as ``hmi-client step-test``
# fits it on the soft-PLC with a second lag (``bench.rig_ms``: it follows the rig's frequency
# response, where the FOPDT model's delay over-states Ms), K in % of the PV span per % of output.
# On a real plant use its own step test's (``rl-agent train --model model.json``). The paper's
# FOPDT model is ``LoopModel(k=3.44, tau=301.19, theta=9.21)``.
RIG_MODEL = LoopModel(k=3.4135, tau=301.12, theta=4.7763, tau2=5.7695)


class AgentConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    # --- TD3 (Algorithm 1 and the paper's hyperparameter table) ---
    # Where a default departs from the paper's table, bench.agent measured it (variants, starts
    # and seeds in docs/design-notes.md, "The agent from both starts").
    actor_lr: float = Field(
        default=0.02,
        gt=0,
        description="learning rate of the PID actor (the paper: 0.002 with Adam, on weights of "
        "the gains themselves; ours are of the gains over their start, see relative_gains)",
    )
    actor_optimizer: Literal["adam", "normalised"] = Field(
        default="adam",
        description="the actor's optimiser: Adam (the paper), or SGD with momentum 0.9 on the "
        "gradient scaled to unit length (the gains share one step size)",
    )
    # bench.actor_gradient: ki's share of the gradient is negative in 43 of the 45 episodes of
    # three pw2 runs, from the first, so Adam moves ki at its full rate all run long, and where
    # it ends is set by how far that takes it (pw2's median final ki is 0.0098-0.0116 on seeds
    # 0-4, the best PID's 0.0186). At half the rate (pw3) the ten-seed medians end at 0.018 and
    # 0.025, and the IAE at 1.05 and 1.15 times the best PID's (pw2: 1.09 and 1.19), its
    # overshoot 0.2-0.5 points above SIMC's; at 0.6 with Ms <= 1.9 on the paper's model (pw4:
    # examples/agent-pw4.toml) 1.03 and 1.16 times, and with Ms <= 1.6 on the second-lag model
    # (s16, the defaults) 1.02 and 1.21 (docs/design-notes.md).
    ki_lr_scale: float = Field(
        default=0.6,
        gt=0,
        le=1,
        description="ki's actor learning rate as a fraction of actor_lr (kp's and ktau's stay "
        "at actor_lr; kd's is kd_lr_scale)",
    )
    kd_lr_scale: float = Field(
        default=1.0,
        gt=0,
        le=1,
        description="kd's actor learning rate as a fraction of actor_lr",
    )
    actor_consensus: bool = Field(
        default=False,
        description="each actor step moves a gain only where the twin critics' gradients on it "
        "agree in sign (Q1's gradient; 0 where Q2's has the other sign)",
    )
    critic_lr: float = Field(default=0.002, gt=0, description="Adam learning rate of the critics")
    gamma: float = Field(
        default=0.998,
        ge=0,
        lt=1,
        description="discount factor per level-loop sample (the paper: 0.99; 0.998 reaches "
        "500 s, past the loop's 300 s lag)",
    )
    polyak: float = Field(
        default=0.995,
        ge=0,
        le=1,
        description="target update rate rho: target = rho*target + (1-rho)*online",
    )
    n_step: int = Field(
        default=120,
        ge=1,
        le=240,
        description="n-step returns: the critic's target sums the next n rewards before it "
        "bootstraps (1 = Algorithm 1's one-step target; 120 = half an episode)",
    )
    policy_delay: int = Field(
        default=4, ge=1, description="critic updates per actor update (the paper: 2)"
    )
    batch_size: int = Field(default=256, ge=1, description="transitions per update")
    replay_size: int = Field(default=10_000, ge=1, description="replay memory, transitions")
    target_noise: float = Field(
        default=0.2, ge=0, description="std of target policy smoothing noise, % of output"
    )
    noise_clip: float = Field(default=0.5, ge=0, description="clip of that noise, % of output")
    # The paper does not say. 60 per 4-minute episode with 32 GRU units keeps an episode's
    # compute at about 1.4 s (median, bench.agent) on this 2-core machine, under the 2 s target
    # (64 units and 100 updates took 4.4 s here).
    # With every state in replay the actor's gradient is the critic's exact one, so Adam moves
    # each gain at its full rate: from kp = 2 kp reaches the Ms wall in about 8 episodes (on a
    # minibatch of 256, half the runs were still below kp 4.5 after 15). It needs
    # stability_repair "project" and critic_warmup 2 (docs/design-notes.md, rows pj1-pw2).
    actor_states: Literal["batch", "replay"] = Field(
        default="replay",
        description="the states each actor step ascends Q on: the critic's minibatch (the "
        "paper), or every state in replay (the kp gradient then holds every setpoint kick)",
    )
    updates_per_episode: int = Field(
        default=60, ge=1, description="TD3 updates after each episode's data"
    )
    # Two episodes: the actor's first step then follows a critic that has seen two episodes of
    # data around the start, not one (from kp = 2, one episode's critic sent kd to 0 in the first
    # step, and it never came back).
    critic_warmup: int = Field(
        default=2,
        ge=0,
        description="episodes after which only the critics learn (the actor's gains stay, "
        "explored around; TD3's update_after): its first steps then follow a critic that has "
        "seen more than one episode",
    )
    # --- networks ---
    history: int = Field(
        default=10, ge=1, description="observations in a state, d + 1 (one per 1 s sample)"
    )
    hidden: int = Field(
        default=32, ge=1, description="GRU hidden size and MLP width of each critic"
    )
    # --- problem ---
    reward: RewardName = Field(
        default="abs_du2",
        description="cost: abs_du2 |e|+w du^2, sq_du2 e^2+w du^2, hybrid, hybrid_du2 "
        "(w: du2_weight)",
    )
    du2_weight: float = Field(
        default=DU2_WEIGHT,
        ge=0,
        description="the move penalty's weight w (the paper's lambda) in the *_du2 costs, du in "
        f"% of output; the paper's own units took {PAPER_DU2_WEIGHT}",
    )
    reward_scale: float = Field(
        default=0.1, gt=0, description="reward multiplier seen by the critic (conditioning only)"
    )
    constrained: bool = Field(
        default=False, description="scale dQ/du by the inverting-gradients rule at u_lo/u_hi"
    )
    u_lo: float = Field(default=0.0, description="level loop output low limit, %")
    u_hi: float = Field(default=100.0, description="level loop output high limit, %")
    tf: float = Field(
        default=0.1,
        ge=0,
        le=1,
        description="derivative filter Tf of the level loop (as in the PLC)",
    )
    init_kp: float = Field(
        default=4.0, gt=0, description="initial kp; ki = kp/60 and kd = 0.01 kp unless given"
    )
    init_ki: float | None = Field(default=None, ge=0, description="initial ki, 1/s (default kp/60)")
    init_kd: float | None = Field(default=None, ge=0, description="initial kd, s (default 0.01 kp)")
    init_ktau: float = Field(default=0.1, gt=0, lt=1, description="initial anti-windup gain ktau")
    bounds: GainBounds = Field(default_factory=GainBounds, description="gains allowed on the PLC")
    # --- exploration and what may be written (rl_agent.safety) ---
    explore_std: float = Field(
        default=0.2,
        ge=0,
        le=1,
        description="per-episode exploration: each written gain is the actor's times "
        "exp(explore_std * N(0,1)) (0 = none, the paper's u = mu(s))",
    )
    # Without it the final write is the actor's gains clipped to the trust region around the
    # last draw: in a three-seed study 7 of 9 runs left the PLC below the actor's gains (kp
    # 4-12 % lower in six), not the actor's the study evaluates. Over ten seeds of bench.agent
    # it changes nothing else (opl: 1.015 and 1.207 times the best PID; s16 1.016 and 1.207).
    on_policy_last: bool = Field(
        default=True,
        description="the last training episode runs the actor's own gains, not a draw: the "
        "final write is then within the trust region of what the plant ran, and is the "
        "actor's (False: it is clipped to the trust region around the last draw)",
    )
    explore_mirrored: bool = Field(
        default=False,
        description="exploratory draws in mirrored pairs: each second draw is the first's "
        "negated, so a pair's gains lie either side of the actor's (symmetric sampling, as in "
        "PGPE)",
    )
    # Log-normal, a kd near 0 (the paper's kd0 = 0.01 kp) is never explored: from kp = 2 eight
    # seeds in ten let kd sink to 0 in the first episodes and never tried it again. Added in
    # seconds, half the draws try 0-6 s of derivative at 2 s (bench.agent, docs/design-notes.md);
    # 5 s with a 4 s kd trust floor (pw1) lets the critic see episodes with several seconds of it
    # from kp = 2 too.
    explore_kd_s: float | None = Field(
        default=5.0,
        ge=0,
        description="std of kd's per-episode exploration in s, added to the actor's kd (not below "
        "0); none = log-normal like kp and ki",
    )
    # Without exploration on u the critic sees the output vary in a given state only through
    # the gains' drift and the per-episode draws (15 setpoint kicks in a run); its dQ/du was
    # then too weak to hold kp up. 0.3 % per 1 s sample, measured in bench.agent.
    explore_u: float = Field(
        default=0.3,
        ge=0,
        le=5,
        description="action exploration: std (% of output, clipped at 3 std) of a seeded step "
        "the PLC adds to each level-loop increment during training (lab.explore_pct, where the "
        "PLC has it; 0 = none)",
    )
    trust_step: float = Field(
        default=0.25,
        gt=0,
        le=1,
        description="trust region: each written gain within (1 +- trust_step) of the gains in force",
    )
    trust_floor: tuple[float, float, float] = Field(
        default=(0.05, 0.0005, 4.0),
        description="absolute step always allowed for kp, ki (1/s), kd (s), so a gain near 0 can "
        "move (kd: from the paper's kd0 = 0.01 kp to the 10-20 s this loop can use)",
    )
    # On the second-lag model (the default `model`) the best PID's Ms is 1.58 (the rig's own:
    # 1.47; the FOPDT fit's: 2.10), and 1.6 is a common robustness target. Runs that reach the
    # wall then end at kp 6.8-7.1 with kd 16-20 s and 8-9 % OS; at 1.7 they pass the optimum to
    # kp 7.8 with 11-12 % OS (bench.agent, docs/design-notes.md rows s16, s17). On the paper's
    # FOPDT model the same wall is at 1.9 (pw4, examples/agent-pw4.toml).
    max_ms: float = Field(
        default=1.6,
        gt=1,
        description="stability check: a tuning whose Ms against `model` exceeds this is not written",
    )
    # With pw2 from kp = 4, 8 % gives 1.07 times the best PID over ten seeds (pw2 alone: 1.09);
    # from kp = 2 it does no better, and against the model the study's step test fits (theta
    # 1.3 s longer) it predicts 15 % for a best PID the rig overshoots by 7, so it steers the
    # agent away from the optimum there (docs/design-notes.md, rows pwos10-pwos8). Off.
    max_os_pct: float | None = Field(
        default=None,
        gt=0,
        description="overshoot check: a tuning whose setpoint step against `model` overshoots "
        "by more than this many % (or than the gains in force, if more) is not written, and "
        "stability_repair applies to it as to Ms; none = no such check",
    )
    # With the replay actor, halving stopped three runs in five from kp = 4 at the wall for the
    # rest of the run (57-74 tunings refused, kd near 0, ki 0.04-0.06, 22-26 % OS): every
    # step's kp part crossed it, so the whole step, kd's and ki's parts too, was undone.
    # Projected, those runs slide along the wall to kd 15-20 s (bench.agent, docs/design-notes.md
    # rows pj1-pw2). With the batch actor it changes nothing measurable.
    stability_repair: Literal["halve", "project"] = Field(
        default="project",
        description="a tuning above max_ms (or max_os_pct) is replaced by: the nearest that "
        "passes, each gain in its trust-region half-width (project: it slides along the wall, "
        "trading ki for kd as kp climbs), or the step halved towards the gains in force (halve)",
    )
    # From kp = 2, three runs in twenty (bench.agent, two sets of plant draws) let kd sink to
    # 1-2 s while kp was low, where derivative only costs moves, and stopped at the wall at kp
    # 5.0-5.3 (IAE 23.3-23.7): measured alike, each unit of kp pushed past the wall came back as
    # about 1 s of kd, less than the actor's own kd steps took away. At 3 the same push is
    # repaired with about 3 s of kd and keeps more of the kp, and those runs climb the wall to
    # kp 5.6-7.1 with kd 4-20 s (IAE 20.4-22.8). Ten seeds from each start (kdu3): 1.008 and 1.083 times the
    # best PID from kp = 4 and kp = 2 (at 1: 1.015 and 1.207; at 2 from kp = 2: 1.118).
    project_kd_scale: float = Field(
        default=3.0,
        ge=1.0,
        le=10.0,
        description="stability_repair project: kd's move is measured in this many of its "
        "trust-region half-widths, so that a tuning over the wall is brought back more by "
        "adding derivative action than by cutting the other gains (1: every gain alike)",
    )
    model: LoopModel = Field(
        default=RIG_MODEL,
        description="the loop's model for the stability check, K in % PV per % output (default: "
        "the virtual rig's, with a second lag)",
    )
    relative_gains: bool = Field(
        default=True,
        description="actor weights are softplus^-1 of each gain over its starting value, so "
        "kp, ki and kd move at comparable relative rates (False: of the gains themselves)",
    )
    kd_unit_s: float | None = Field(
        default=10.0,
        gt=0,
        description="the actor's kd is its weight times this many s (a step moves kd by a fixed "
        "amount); none = like kp and ki (relative_gains)",
    )
    # Below about 1 s (kd_unit_s / KD_BETA) kd's weight is exponential: from kp = 2 the first
    # actor steps, while derivative only slows a loop that slow, took kd from 0.02 s to 0.0001,
    # where the steps up it needs once kp is high take episodes. Held at 0.5 s one seed in five
    # more then builds derivative (pw2; bench.agent).
    kd_floor_s: float = Field(
        default=0.5,
        ge=0,
        description="the actor's kd never below this many s (0 = none; the written kd may be "
        "lower, from exploration)",
    )
    # --- the pretrained agent (rl-agent train --pretrained; rl_agent.meta, docs/design-notes.md) ---
    pretrained_episodes: int = Field(
        default=10,
        ge=0,
        description="with --pretrained: episodes whose gains the pretrained tuner proposes; "
        "then TD3's actor goes on from its last, within the trust region",
    )
    # The factor and the derivative time were measured on the 20 held-out tanks in process
    # (docs/design-notes.md, "One episode: what held the first write back"): at x 4 with kd's
    # 4 s floor the first write's robust merit was 1.21 / 2.02 times the robust best (median /
    # worst), 36 of 40 over a constraint; the tuner's own proposals were 1.05 / 1.51, 9 of 40.
    pretrained_factor: float = Field(
        default=10.0,
        gt=1,
        le=10,
        description="with --pretrained: the largest change of a gain per episode, as a factor "
        "(with the trust region's floors), instead of trust_step; bounds and the Ms check stay",
    )
    pretrained_td_s: float = Field(
        default=20.0,
        ge=0,
        le=120,
        description="with --pretrained: kd may always rise to this derivative time times kp, "
        "s, whatever the factor (kd starts near 0, the paper's 0.01 kp, which no factor moves)",
    )
    pretrained_model_episodes: int = Field(
        default=0,
        ge=0,
        description="with --pretrained: after each of these first episodes, a model identified "
        "from the episodes so far proposes its robust best where it predicts that better than "
        "the pretrained tuner's answer (rl_agent.episode_model; 0 = the tuner alone, the "
        "default: on the held-out tanks 3 such episodes ended 1.33 / 1.12 times the robust best "
        "after 1 / 3 episodes in median, against the tuner's 1.21 / 1.05)",
    )
    pretrained_max_ms: float = Field(
        default=2.0,
        gt=1,
        description="with --pretrained: the Ms limit (max_ms) unless max_ms is set; the best PIDs "
        "of the family's held-out tanks lie at Ms 1.35-2.4 on their step-test models",
    )
    seed: int = Field(default=0, ge=0, description="seed for torch, numpy and random")

    @model_validator(mode="after")
    def _checks(self) -> AgentConfig:
        if self.u_lo >= self.u_hi:
            raise ValueError("u_lo must be below u_hi")
        if not self.model.k_pct > 0:
            raise ValueError("model.k: the level loop's process gain must be > 0")
        return self

    @property
    def initial_gains(self) -> tuple[float, float, float, float]:
        start = paper_start(self.init_kp)
        ki = self.init_ki if self.init_ki is not None else start.ki
        kd = self.init_kd if self.init_kd is not None else start.kd
        return start.kp, ki, kd, self.init_ktau
