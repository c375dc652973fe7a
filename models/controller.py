"""The recurrent convolutional controller (paper, "Neural Network Controller Design").

One call is one control step: the spheres' state and goals become 7 maps per sphere on the 8x8 emitter grid
(models.features), concatenated with the hidden state; a stem convolution and `depth` normalised residual conv
blocks process them; two 1x1 heads give the 64 emitter outputs (sigmoid, in [0, 1]) and the hidden-state
update (scaled residual). With error_maps, 5 more maps per sphere (the goal's offset and the sphere's
horizontal velocity, at sub-unit resolution) enter through a convolution of their own whose output is added to
the stem's; it starts at zero, so switching them on for a fine-tune starts from the trained policy's outputs.
With output_traces, the hidden state carries after its M_h channels one map per time constant tau: the
policy's own outputs averaged exponentially over about tau steps, a record of the flow its emitters have built
(which it cannot see), entering through another convolution that starts at zero.
With error_averages, the hidden state carries after those, for every time constant tau, each sphere's error
to its goal (x, y, z, domain units) averaged exponentially over about tau steps, held as maps of one value; it
is seen on the sphere's footprint, like the error maps, through a third convolution that starts at zero. A
policy that sees only the present error holds a hovering sphere with an offset (the held spheres sag) and
answers a slow drift late; the averaged error is what a controller's integral term acts on.
With velocity_changes, the hidden state carries last each sphere's velocity at the step before and whether
there was one; the change since then (x, y, z, units per time per step), squashed by tanh at
scales.velocity_change_scale, is seen on the sphere's footprint through a fourth convolution that starts at
zero. It is the fluid's push on the sphere (with gravity), which the velocity shows only once it has acted for
a while: a hover is buffeted by a flow the policy cannot see, and this is where the flow first shows.
The controller sees only the spheres' state, never the fluid, so one trained at one grid resolution can drive a
simulation at another; the one exception is a diagnostic: with flow_oracle it is also given the fluid's velocity
per tile column (models.flow_oracle), through a fifth convolution that starts at zero, to measure whether
knowing the flow would help it (such a policy is not one of the task's).
"""

from __future__ import annotations

import dataclasses
import math

import torch
from torch import nn

from models.features import (
    ERROR_MAPS_PER_SPHERE,
    MAPS_PER_SPHERE,
    FeatureScales,
    integrated_offsets,
    observation_maps,
    pursued_goals,
    reach_gate,
    reach_lift,
    updated_lines,
)
from models.flow_oracle import FLOW_MAP_CHANNELS


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """Architecture; stored as JSON beside a pretrained policy's weights."""

    num_spheres: int = 1  # K, spheres the policy controls; its input has 7K observation channels
    feature_channels: int = 32  # M_theta, channels of every conv layer
    hidden_channels: int = 16  # M_h, channels of the recurrent hidden state (one vector per emitter tile)
    depth: int = 3  # residual conv blocks after the stem; with the stem they see +-4 tiles around a pixel
    dropout: float = 0.1  # dropout on the hidden state in training, for generalisation to longer episodes
    residual_scale: float = 0.1  # step size of the hidden update h <- h + s * (tanh(head) - h)
    norm_groups: int = 4  # GroupNorm groups (per-sample normalisation; training batches are small)
    # > 0: every output is multiplied by features.reach_gate, one half on the tiles this far from the nearest
    # sphere (domain units) and off beyond, so that a policy cannot spend fluid far from the spheres; 0: no gate
    emitter_reach: float = 0.0
    emitter_reach_ramp: float = 10.0  # width of the gate's linear ramp from on to off (domain units)
    # > 0 (with emitter_reach): the gate is lifted, every emitter free, while some sphere is farther than this
    # from its goal (domain units; features.reach_lift), so that a long trip gets the jets it needs; 0: never
    emitter_reach_lift: float = 0.0
    emitter_reach_lift_ramp: float = 10.0  # width of the lift's linear ramp (domain units)
    # the 5 error maps per sphere (models.features) as a further input, through a convolution of their own
    error_maps: bool = False
    # time constants (control steps) of the exponential averages of the policy's own outputs that it sees as
    # well, carried in its hidden state; (): none
    output_traces: tuple[float, ...] = ()
    # time constants (control steps) of the exponential averages of each sphere's error to its goal that it
    # sees as well, carried in its hidden state; (): none
    error_averages: tuple[float, ...] = ()
    # each sphere's change of velocity since the step before as a further input, its last velocity carried in
    # the hidden state
    velocity_changes: bool = False
    # a diagnostic, not a policy of the task: it is also given the fluid's velocity per tile column and height band
    # (models.flow_oracle.flow_maps) as a further input, through a convolution of its own
    flow_oracle: bool = False
    # > 0: the goal the policy sees runs this far ahead of the sphere (domain units) along the straight line from
    # where it stood when its goal was set (features.pursued_goals; models.pursuit), the line carried in the
    # hidden state; 0: the goal itself
    pursuit_lead: float = 0.0
    # in [0, 1): the share of each emitter's last output in its next, an exponential filter (models.pursuit), the
    # last outputs carried in the hidden state; 0: none
    output_smoothing: float = 0.0
    # > 0: the goal the policy sees is moved back by the sphere's velocity times this (time units) before anything
    # else sees it, the pursuit included, so that the policy steers as if the sphere were where it is heading: a
    # damping of its sway (models.pursuit). The goal so moved moves with every change of velocity, so a pursued
    # line restarts at each step from where the sphere stands, its lead pointing at the moved goal; 0: none
    goal_damping: float = 0.0
    # > 0: the goal the policy sees is moved as well by an integral of the sphere's error to its goal, this share
    # of the error added at each step while the sphere is within goal_integral_radius of its goal, so that a
    # lasting offset (the policy's own, or an unseen wind's) is steered out (features.integrated_offsets;
    # models.pursuit); the integral carried in the hidden state, reset when the goal moves; 0: none
    goal_integral: float = 0.0
    goal_integral_radius: float = 8.0  # the integral grows only while the sphere is this near its goal (units)
    goal_integral_limit: float = 10.0  # the integral's length is kept below this (domain units)
    scales: FeatureScales = dataclasses.field(default_factory=FeatureScales)  # observation geometry/scales

    def __post_init__(self) -> None:
        checks = [
            (self.num_spheres >= 1, "num_spheres must be >= 1"),
            (self.feature_channels >= 1, "feature_channels must be >= 1"),
            (self.hidden_channels >= 1, "hidden_channels must be >= 1"),
            (self.depth >= 0, "depth must be >= 0"),
            (0.0 <= self.dropout < 1.0, "dropout must be in [0, 1)"),
            (0.0 < self.residual_scale <= 1.0, "residual_scale must be in (0, 1]"),
            (self.emitter_reach >= 0.0, "emitter_reach must be >= 0 (0: no gate)"),
            (self.emitter_reach_ramp > 0.0, "emitter_reach_ramp must be > 0"),
            (self.emitter_reach_lift >= 0.0, "emitter_reach_lift must be >= 0 (0: no lift)"),
            (
                self.emitter_reach_lift == 0.0 or self.emitter_reach > 0.0,
                "emitter_reach_lift lifts the reach gate: it needs emitter_reach > 0 (or set both to 0)",
            ),
            (self.emitter_reach_lift_ramp > 0.0, "emitter_reach_lift_ramp must be > 0"),
            (all(tau >= 1.0 for tau in self.output_traces), "every output trace's time constant must be >= 1 step"),
            (all(tau >= 1.0 for tau in self.error_averages), "every error average's time constant must be >= 1 step"),
            (self.pursuit_lead >= 0.0, "pursuit_lead must be >= 0 (0: the goal itself)"),
            (0.0 <= self.output_smoothing < 1.0, "output_smoothing must be in [0, 1) (0: none)"),
            (self.goal_damping >= 0.0, "goal_damping must be >= 0 (0: none)"),
            (0.0 <= self.goal_integral < 1.0, "goal_integral must be in [0, 1) (0: none)"),
            (self.goal_integral_radius > 0.0, "goal_integral_radius must be > 0"),
            (self.goal_integral_limit > 0.0, "goal_integral_limit must be > 0"),
            (
                self.norm_groups >= 1 and self.feature_channels % self.norm_groups == 0,
                "feature_channels must be a multiple of norm_groups",
            ),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"ControllerConfig: {message} (got {self})")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> ControllerConfig:
        data = dict(data)
        scales = FeatureScales(**data.pop("scales", {}))
        # JSON stores the tuples as lists
        traces = tuple(float(tau) for tau in data.pop("output_traces", ()))
        averages = tuple(float(tau) for tau in data.pop("error_averages", ()))
        return cls(**data, output_traces=traces, error_averages=averages, scales=scales)

    @property
    def average_channels(self) -> int:
        """Hidden-state channels of the error averages: 3 (x, y, z) per sphere and time constant."""
        return 3 * self.num_spheres * len(self.error_averages)

    @property
    def change_channels(self) -> int:
        """Hidden-state channels of the velocity changes: each sphere's last velocity (x, y, z), then 1 once
        there is one."""
        return 3 * self.num_spheres + 1 if self.velocity_changes else 0

    @property
    def line_channels(self) -> int:
        """Hidden-state channels of the pursued lines: each sphere's start (x, y, z), its goal, then 1 once held."""
        return 6 * self.num_spheres + 1 if self.pursuit_lead > 0 else 0

    @property
    def integral_channels(self) -> int:
        """Hidden-state channels of the goal integral: each sphere's integral (x, y, z), then the goal it is of."""
        return 6 * self.num_spheres if self.goal_integral > 0 else 0

    @property
    def smoothing_channels(self) -> int:
        """Hidden-state channels of the output smoothing: the last outputs, one map."""
        return 1 if self.output_smoothing > 0 else 0

    @property
    def state_channels(self) -> int:
        """Channels of the hidden state as the policy passes it on: M_h, one per output trace, the error averages,
        the last velocities, the pursued lines, the goal integrals, the last outputs."""
        parts = (self.hidden_channels, len(self.output_traces), self.average_channels, self.change_channels)
        return sum(parts) + self.line_channels + self.integral_channels + self.smoothing_channels


class ConvBlock(nn.Module):
    """Pre-norm residual block: x + conv3x3(relu(norm(x)))."""

    def __init__(self, channels: int, groups: int):
        super().__init__()
        self.norm = nn.GroupNorm(groups, channels)
        self.conv = nn.Conv2d(channels, channels, kernel_size=3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv(torch.relu(self.norm(x)))


class RecurrentConvController(nn.Module):
    """policy(positions, velocities, goals, h) -> (outputs, h): one control step."""

    def __init__(self, config: ControllerConfig):
        super().__init__()
        self.config = config
        c = config
        in_channels = MAPS_PER_SPHERE * c.num_spheres + c.hidden_channels
        # The observation maps and the hidden state differ in scale; normalising their concatenation first
        # is where the all-equal initial hidden state (1/sqrt(M_h), not 0) matters.
        self.input_norm = nn.GroupNorm(1, in_channels)
        self.stem = nn.Conv2d(in_channels, c.feature_channels, kernel_size=3, padding=1)
        if c.error_maps:
            # Outside the input normalisation, which would rescale the other maps by their presence; zero at
            # first, so that a policy trained without them keeps its outputs when they are switched on.
            self.error_stem = nn.Conv2d(ERROR_MAPS_PER_SPHERE * c.num_spheres, c.feature_channels, 3, padding=1)
            nn.init.zeros_(self.error_stem.weight)
            nn.init.zeros_(self.error_stem.bias)
        if c.output_traces:
            # Zero at first for the same reason; the traces lie in [0, 1], as the outputs do.
            self.trace_stem = nn.Conv2d(len(c.output_traces), c.feature_channels, 3, padding=1)
            nn.init.zeros_(self.trace_stem.weight)
            nn.init.zeros_(self.trace_stem.bias)
            self.register_buffer("trace_rates", 1.0 / torch.tensor(c.output_traces), persistent=False)
        if c.error_averages:
            self.average_stem = nn.Conv2d(c.average_channels, c.feature_channels, 3, padding=1)
            nn.init.zeros_(self.average_stem.weight)
            nn.init.zeros_(self.average_stem.bias)
            self.register_buffer("average_rates", 1.0 / torch.tensor(c.error_averages), persistent=False)
        if c.velocity_changes:
            self.change_stem = nn.Conv2d(3 * c.num_spheres, c.feature_channels, 3, padding=1)
            nn.init.zeros_(self.change_stem.weight)
            nn.init.zeros_(self.change_stem.bias)
        if c.flow_oracle:
            self.flow_stem = nn.Conv2d(FLOW_MAP_CHANNELS, c.feature_channels, 3, padding=1)
            nn.init.zeros_(self.flow_stem.weight)
            nn.init.zeros_(self.flow_stem.bias)
        self.blocks = nn.ModuleList(ConvBlock(c.feature_channels, c.norm_groups) for _ in range(c.depth))
        self.out_norm = nn.GroupNorm(c.norm_groups, c.feature_channels)
        self.emitter_head = nn.Conv2d(c.feature_channels, 1, kernel_size=1)
        self.hidden_head = nn.Conv2d(c.feature_channels, c.hidden_channels, kernel_size=1)
        self.hidden_dropout = nn.Dropout(c.dropout)

    def take_over(self, source: RecurrentConvController) -> None:
        """Take over the weights of a policy with fewer residual blocks or feature channels, or without the error
        maps, output traces, error averages, velocity changes or flow oracle, and otherwise the same weight shapes.

        The blocks beyond the source's come after them with their convolutions zeroed, so each is the identity,
        and the error maps', the traces', the averages', the velocity changes' and the flow's convolutions start at
        zero. The source's channels are the first M_theta of this policy's, in the same normalisation groups (a wider
        policy keeps the group size); the new channels compute from everything, but nothing reads them yet: the
        weights from them into the source's channels and into the heads start at zero. So this policy gives the
        source's outputs until training moves them, and a deeper policy (each block sees one tile further), a
        wider one, or one that sees more, can be fine-tuned from a trained one instead of trained from scratch.
        """
        if source.config.depth > self.config.depth:
            raise ValueError(f"source has {source.config.depth} blocks, more than this policy's {self.config.depth}")
        width, own_width = source.config.feature_channels, self.config.feature_channels
        group_size = width // source.config.norm_groups
        if width > own_width or own_width // self.config.norm_groups != group_size:
            raise ValueError(
                f"source has {width} feature channels in groups of {group_size}: this policy needs at least as many, "
                f"in groups of the same size, and has {own_width} in {self.config.norm_groups} groups"
            )
        if source.config.error_maps and not self.config.error_maps:
            raise ValueError("source sees the error maps and this policy does not")
        if source.config.output_traces and source.config.output_traces != self.config.output_traces:
            raise ValueError(
                f"source sees output traces {source.config.output_traces}, this policy {self.config.output_traces}"
            )
        if source.config.error_averages and source.config.error_averages != self.config.error_averages:
            raise ValueError(
                f"source sees error averages {source.config.error_averages}, this policy {self.config.error_averages}"
            )
        if source.config.velocity_changes and not self.config.velocity_changes:
            raise ValueError("source sees the velocity changes and this policy does not")
        if source.config.flow_oracle and not self.config.flow_oracle:
            raise ValueError("source sees the fluid (flow_oracle) and this policy does not")
        for block in self.blocks[source.config.depth :]:
            nn.init.zeros_(block.conv.weight)
            nn.init.zeros_(block.conv.bias)
        own = self.state_dict()
        for name, weight in source.state_dict().items():
            leading = tuple(slice(0, n) for n in weight.shape)  # the source's channels come first
            if weight.dim() > 1:  # convolutions: the source's outputs read none of the new inputs
                own[name][: weight.shape[0], weight.shape[1] :] = 0.0
            own[name][leading] = weight
        self.load_state_dict(own)

    def initial_hidden(self, batch_size: int, device=None, dtype=None) -> torch.Tensor:
        """h_0: [batch_size, state_channels, G, G], every element 1/sqrt(M_h), the traces' 0 (nothing emitted),
        the error averages' 0 (no error seen), the last velocities' and the lines' 0 (none seen yet), the goal
        integrals' 0, the last outputs' 0 (every emitter off)."""
        param = self.stem.weight
        c = self.config
        g = c.scales.grid
        h = torch.full(
            (batch_size, c.hidden_channels, g, g),
            1.0 / math.sqrt(c.hidden_channels),
            device=device or param.device,
            dtype=dtype or param.dtype,
        )
        return torch.cat([h, h.new_zeros(batch_size, c.state_channels - c.hidden_channels, g, g)], dim=1)

    @property
    def sees_flow(self) -> bool:
        """Whether each call needs `flow` (ControllerConfig.flow_oracle; models.flow_oracle.flow_inputs)."""
        return self.config.flow_oracle

    def forward(
        self,
        positions: torch.Tensor,
        velocities: torch.Tensor,
        goals: torch.Tensor,
        h: torch.Tensor,
        flow: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """positions, velocities, goals: [B, K, 3]; h: [B, state_channels, G, G] (initial_hidden); flow: the flow
        maps [B, 9, G, G] (models.flow_oracle) for a policy with flow_oracle, ignored by any other.

        Returns outputs [B, G, G] in [0, 1] (emitter (i, j), i along x) and the next hidden state.
        """
        c = self.config
        if positions.dim() != 3 or positions.shape[1] != c.num_spheres:
            raise ValueError(
                f"this policy controls {c.num_spheres} sphere(s): positions must be "
                f"[B, {c.num_spheres}, 3], got {list(positions.shape)}"
            )
        g = c.scales.grid
        if h.shape != (positions.shape[0], c.state_channels, g, g):
            raise ValueError(
                f"hidden state must be [{positions.shape[0]}, {c.state_channels}, {g}, {g}] "
                f"(policy.initial_hidden(batch_size)), got {list(h.shape)}"
            )
        if c.flow_oracle and flow is None:
            raise ValueError(
                "this policy sees the fluid (flow_oracle, a diagnostic): pass "
                "the flow maps at every step (models.flow_oracle.flow_inputs)"
            )
        param = self.stem.weight
        positions, velocities, goals = (t.to(param.device, param.dtype) for t in (positions, velocities, goals))
        h, traces, averages, last, lines, integrals, last_outputs = self._state_parts(h)
        if c.goal_integral > 0:
            offsets, held = integrated_offsets(
                integrals[..., 0, 0], positions, goals, c.goal_integral, c.goal_integral_radius, c.goal_integral_limit
            )  # [B, K, 3], [B, 6K]
            goals = goals + offsets
            integrals = held[..., None, None].expand_as(integrals)
        if c.goal_damping > 0:
            goals = goals - c.goal_damping * velocities
        if c.pursuit_lead > 0:
            starts, held = updated_lines(lines[..., 0, 0], positions, goals)  # [B, K, 3], [B, 6K + 1]
            goals = pursued_goals(positions, starts, goals, c.pursuit_lead)
            lines = held[..., None, None].expand_as(lines)
        maps = observation_maps(positions, velocities, goals, c.scales, c.error_maps)  # [B, 7K (+ 5K), G, G]
        seen = MAPS_PER_SPHERE * c.num_spheres
        maps, errors = maps[:, :seen], maps[:, seen:]  # [B, 7K, G, G], [B, 5K or 0, G, G]
        masks = maps[:, ::MAPS_PER_SPHERE]  # [B, K, G, G]: each sphere's maps begin with its footprint mask
        x = torch.cat([maps, self.hidden_dropout(h)], dim=1)  # [B, 7K + M_h, G, G]
        x = self.stem(self.input_norm(x))  # [B, M_theta, G, G]
        if c.error_maps:
            x = x + self.error_stem(errors)
        if c.output_traces:
            x = x + self.trace_stem(traces)
        if c.error_averages:
            averages = self._averaged_errors(averages, positions, goals)  # [B, 3Kn, G, G]
            x = x + self.average_stem(self._on_footprints(averages[..., 0, 0], masks, c.scales.error_average_scale))
        if c.velocity_changes:
            changes, last = self._velocity_changes(last, velocities)  # [B, 3K], [B, 3K + 1, G, G]
            x = x + self.change_stem(self._on_footprints(changes, masks, c.scales.velocity_change_scale))
        if c.flow_oracle:
            x = x + self.flow_stem(flow.to(param.device, param.dtype))
        for block in self.blocks:
            x = block(x)
        x = torch.relu(self.out_norm(x))
        outputs = torch.sigmoid(self.emitter_head(x)).squeeze(1)  # [B, G, G]
        if c.emitter_reach > 0:
            gate = reach_gate(positions, c.scales, c.emitter_reach, c.emitter_reach_ramp)  # [B, G, G]
            if c.emitter_reach_lift > 0:
                lift = reach_lift(positions, goals, c.emitter_reach_lift, c.emitter_reach_lift_ramp)  # [B]
                gate = gate + (1.0 - gate) * lift[:, None, None]
            outputs = outputs * gate
        if c.output_smoothing > 0:
            outputs = c.output_smoothing * last_outputs[:, 0] + (1.0 - c.output_smoothing) * outputs
            last_outputs = outputs.unsqueeze(1)
        # Scaled residual update towards a bounded target: |h| stays <= 1 however long the episode runs.
        h = h + c.residual_scale * (torch.tanh(self.hidden_head(x)) - h)  # [B, M_h, G, G]
        if c.output_traces:
            rates = self.trace_rates.to(traces.dtype)[:, None, None]  # [traces, 1, 1]
            traces = traces + rates * (outputs.unsqueeze(1) - traces)  # [B, traces, G, G]
        return outputs, torch.cat([h, traces, averages, last, lines, integrals, last_outputs], dim=1)

    def shifted_traces(self, h: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
        """h as forward returned it ([B, state_channels, G, G]), its output traces moved as if the emitters had
        got the outputs forward returned plus `shift` ([B, G, G]): an ensemble's (models.ensemble) emitters get the
        members' mean, not this policy's own. Without output traces, h as it is."""
        c = self.config
        if not c.output_traces:
            return h
        h, traces, *rest = self._state_parts(h)
        rates = self.trace_rates.to(traces.dtype)[:, None, None]  # [traces, 1, 1]
        return torch.cat([h, traces + rates * shift.unsqueeze(1), *rest], dim=1)

    def _state_parts(self, h: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The passed-on state [B, state_channels, G, G] -> hidden state, output traces, error averages, last
        velocities, pursued lines, goal integrals, last outputs."""
        c = self.config
        parts = [c.hidden_channels, len(c.output_traces), c.average_channels, c.change_channels]
        return h.split([*parts, c.line_channels, c.integral_channels, c.smoothing_channels], dim=1)

    def _velocity_changes(self, last: torch.Tensor, velocities: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(changes [B, 3K], next [B, 3K + 1, G, G]): each sphere's velocity minus the last one held in `last`
        (maps of one value; 0 at the first step, when there is none), and the state holding the present one."""
        now = velocities.flatten(1)  # [B, 3K]
        held = last[..., 0, 0]  # [B, 3K + 1]: the last velocities, then whether there are any
        changes = (now - held[:, :-1]) * held[:, -1:]
        b, g = last.shape[0], last.shape[-1]
        state = torch.cat([now, torch.ones_like(held[:, -1:])], dim=1)
        return changes, state.view(b, -1, 1, 1).expand(b, -1, g, g)

    def _averaged_errors(self, averages: torch.Tensor, positions: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
        """The error averages [B, 3Kn, G, G] (channel (tau, sphere, axis), each map one value) moved towards the
        present error goal - position (domain units), each at the rate 1 / tau; the present error counts at once."""
        param = self.stem.weight
        error = (goals - positions).flatten(1)  # [B, 3K]
        rates = self.average_rates.to(param.dtype)  # [n]
        b, g = averages.shape[0], averages.shape[-1]
        now = averages[..., 0, 0].view(b, len(rates), -1)  # [B, n, 3K]
        now = now + rates[:, None] * (error[:, None] - now)
        return now.reshape(b, -1, 1, 1).expand(b, averages.shape[1], g, g)

    @staticmethod
    def _on_footprints(values: torch.Tensor, masks: torch.Tensor, scale: float) -> torch.Tensor:
        """What the policy sees of per-sphere vectors, values [B, 3Kn] (channel (n, sphere, axis)): each squashed
        by tanh at `scale` on its sphere's footprint mask (masks [B, K, G, G], models.features), [B, 3Kn, G, G]."""
        b, k, g = values.shape[0], masks.shape[1], masks.shape[-1]
        squashed = torch.tanh(values / scale).view(b, -1, k, 3, 1, 1)
        return (squashed * masks[:, None, :, None]).view(b, -1, g, g)
