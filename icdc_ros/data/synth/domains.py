"""Visual domains (weather × daytime × season) and the presets of the generator.

A domain fixes the lighting, sky, snow cover, foliage and sensor of one trajectory. Intensities
are linear radiance before the camera's exposure and gamma; the image is 8-bit grayscale like
4Seasons' cameras.
"""
from __future__ import annotations

from dataclasses import dataclass, replace


@dataclass(frozen=True)
class Domain:
    name: str
    weather: str
    daytime: str
    season: str
    date: str  # recording start, UTC, "YYYY-MM-DDTHH:MM:SS" (the trajectory's timestamps start here)
    sun: float = 0.0  # direct sun irradiance
    sun_elevation_deg: float = 40.0
    sun_azimuth_deg: float = 30.0  # from +x towards +y
    shadows: bool = False  # cast shadows (shadow rays towards the sun)
    ambient: float = 0.6  # sky (diffuse) irradiance on an upward surface
    sky_zenith: float = 0.7  # sky radiance at the zenith / at the horizon
    sky_horizon: float = 0.9
    foliage: str = "green"  # 'green' | 'autumn' | 'bare' (no tree crowns)
    snow: float = 0.0  # 0..1 snow cover on upward-facing surfaces
    headlights: float = 0.0  # headlight intensity at 1 m on the optical axis
    emissive: float = 0.0  # radiance of lit windows, signs, street lamps
    exposure: float = 1.0
    gamma: float = 2.2
    read_noise_dn: float = 1.0  # sensor noise in 8-bit digital numbers
    shot_noise: float = 0.3  # shot-noise factor (DN per sqrt(DN))
    blur_px: float = 0.0  # optical blur (sigma, pixels) e.g. for fog or motion at night
    exposure_s: float = 0.004  # written to times.txt

    def labels(self, place: str, extras: tuple[str, ...] = ()) -> dict:
        """The domain labels dict of a trajectory (bag metadata / ``domain`` topic / domain.json)."""
        return {"place": place, "domain": self.name, "weather": self.weather, "daytime": self.daytime,
                "season": self.season, "foliage": self.foliage, "snow": self.snow > 0,
                "extra_objects": list(extras), "synthetic": True}


DOMAINS: dict[str, Domain] = {d.name: d for d in (
    Domain("sunny", "clear", "day", "summer", "2020-06-12T10:10:57", sun=2.6, sun_elevation_deg=33,
           sun_azimuth_deg=65, shadows=True, ambient=0.4, sky_zenith=0.55, sky_horizon=1.0, exposure=0.75,
           exposure_s=0.0012),
    Domain("overcast", "overcast", "day", "spring", "2020-04-07T10:20:32", ambient=1.0, sky_zenith=1.1,
           sky_horizon=1.2, foliage="green", exposure=0.95, read_noise_dn=1.5, exposure_s=0.006),
    Domain("snow", "snow", "day", "winter", "2021-02-25T13:51:57", sun=0.0, ambient=1.0, sky_zenith=1.15,
           sky_horizon=1.25, foliage="bare", snow=1.0, exposure=0.8, read_noise_dn=1.5, exposure_s=0.003),
    Domain("autumn", "clear", "day", "autumn", "2020-10-08T09:57:28", sun=1.6, sun_elevation_deg=22,
           sun_azimuth_deg=-60, shadows=True, ambient=0.55, sky_zenith=0.8, sky_horizon=1.0, foliage="autumn",
           exposure=0.9, exposure_s=0.002),
    Domain("dusk", "clear", "dusk", "autumn", "2020-10-21T17:48:03", ambient=0.07, sky_zenith=0.05,
           sky_horizon=0.3, foliage="autumn", headlights=2.5, emissive=0.9, exposure=2.2, read_noise_dn=4.0,
           shot_noise=0.8, blur_px=0.5, exposure_s=0.03),
    Domain("night", "clear", "night", "winter", "2020-12-03T21:15:40", ambient=0.012, sky_zenith=0.01,
           sky_horizon=0.04, foliage="bare", headlights=3.0, emissive=1.0, exposure=3.0, read_noise_dn=5.0,
           shot_noise=1.0, blur_px=0.6, exposure_s=0.05),
)}


# Severity: how far a domain sits from the neutral one (overcast spring day). 1 = the domain as defined
# above; s < 1 moves each radiometric quantity towards the neutral domain's — geometrically for the
# positive light levels (ambient, sky, exposure: a night at s = 0.5 is as many stops brighter as it is
# darker than overcast at s = 1), linearly for the rest (sun, snow, headlights, emissive, noise, blur). The
# kinds stay: shadows, foliage, snow on or off, and the sun's direction do not change with s.
NEUTRAL = "overcast"
_GEOMETRIC = ("ambient", "sky_zenith", "sky_horizon", "exposure", "exposure_s")
_LINEAR = ("sun", "snow", "headlights", "emissive", "read_noise_dn", "shot_noise", "blur_px")


def with_severity(domain: Domain, severity: float, neutral: Domain | None = None) -> Domain:
    """``domain`` at ``severity`` (module comment above); ``severity`` 1 returns it unchanged. A domain that
    keeps its kind needs a positive severity (snow at s = 0 would have no snow)."""
    if not 0 < severity <= 1:
        raise ValueError(f"severity must be in (0, 1], got {severity}")
    if severity == 1:
        return domain
    n = neutral or DOMAINS[NEUTRAL]
    new = {f: float(getattr(n, f) * (getattr(domain, f) / getattr(n, f)) ** severity) for f in _GEOMETRIC}
    new |= {f: float(getattr(n, f) + severity * (getattr(domain, f) - getattr(n, f))) for f in _LINEAR}
    return replace(domain, **new)


@dataclass(frozen=True)
class TrajectorySpec:
    """One trajectory: its domain, and which extra objects (geometric changes) it sees."""
    domain: str
    extras: tuple[str, ...] = ()
    name: str | None = None  # the trajectory's name suffix (default: the domain's name → "<place>_<domain>")


@dataclass(frozen=True)
class PlaceSpec:
    name: str
    layout: str  # 'straight' | 'corner' | 'loop'
    trajectories: tuple[TrajectorySpec, ...]


# The paper trains on two places and tests on the third; the third (a loop with revisits) is the
# test place and carries the hardest domain mix (sunny with shadows, snow with bare trees, night).
PLACES = (
    PlaceSpec("P1", "straight", (TrajectorySpec("sunny"), TrajectorySpec("snow", ("barrier",)),
                                 TrajectorySpec("dusk", ("van",)))),
    PlaceSpec("P2", "corner", (TrajectorySpec("overcast"), TrajectorySpec("autumn", ("barrier",)),
                               TrajectorySpec("night", ("van",)))),
    PlaceSpec("P3", "loop", (TrajectorySpec("sunny"), TrajectorySpec("snow", ("barrier",)),
                             TrajectorySpec("night", ("van",)))),
)


@dataclass(frozen=True)
class Preset:
    """Generator configuration. ``length_m``: nominal distance of a drive (each trajectory drives
    ``length_m`` × a speed factor in [0.9, 1.15]); ``rate_hz``: frame rate of the timestamps;
    ``depth_bits``: mantissa bits of the float32 depth truth (rounded to nearest; 23 = exact)."""
    name: str
    width: int
    height: int
    frames: int
    length_m: float
    rate_hz: float = 10.0
    stereo: bool = True
    places: tuple[PlaceSpec, ...] = PLACES
    baseline_m: float = 0.3
    gnss_fraction: float = 0.22
    depth_bits: int = 23  # float32 mantissa bits kept in the depth truth (23 = exact float32)
    severity: float = 1.0  # of every domain, every place (``with_severity``) ...
    domain_severity: tuple[tuple[str, float], ...] = ()  # ... but these domains' own, e.g. (("night", 0.2),)

    def domain(self, name: str) -> Domain:
        """The domain ``name`` as this preset renders it (at its severity: the domain's own, else the preset's),
        the same in every place."""
        return with_severity(DOMAINS[name], dict(self.domain_severity).get(name, self.severity))


PRESETS: dict[str, Preset] = {p.name: p for p in (
    # the committed sample: 3 places × 3 trajectories, 200×100, 50 frames at 5 Hz over ~110 m; depth
    # rounded to 11 mantissa bits (relative error ≤ 2^-12 = 0.024 %, ≤ 1 cm within 40 m) so that the
    # zstd-compressed bags stay well under the 30 MB budget of bags/; cam0 only, so that the budget
    # also holds the NeRF blocks and checkpoints shipped with the sample (stereo: `sample_stereo`, `default`)
    Preset("sample", 200, 100, 50, 110.0, rate_hz=5.0, stereo=False, depth_bits=11),
    # the sample's first place with both cameras (same poses and depth truth as the sample's P1; cam0 images
    # equal up to sensor noise): stereo depth supervision of NeRFs at the sample's scale (RESULTS_correspondences)
    Preset("sample_stereo", 200, 100, 50, 110.0, rate_hz=5.0, stereo=True, depth_bits=11, places=PLACES[:1]),
    # the calibrated sample (bench/calibrate_domains.py candidate s400_sev035_k512_f40, bench/RESULTS_sample.md):
    # the official R2D2 in the paper's regime on the test place at 400×200 with every domain at severity 0.35
    # (k = 512 keypoints), both cameras, 40 frames at 5 Hz; depth truth rounded to 7 mantissa bits (≤ 0.4 %,
    # 4 cm at 10 m) and png camera images (`make sample SAMPLE_PRESET=sample_next`) so that bags + blocks fit
    # bags/'s 50 MB
    Preset("sample_next", 400, 200, 40, 110.0, rate_hz=5.0, stereo=True, depth_bits=7, severity=0.35),
    Preset("default", 400, 200, 100, 110.0, rate_hz=10.0),
    Preset("test", 96, 48, 8, 14.0, rate_hz=10.0,
           places=(PlaceSpec("P1", "straight", (TrajectorySpec("sunny"), TrajectorySpec("snow", ("barrier",)))),)),
    # two tiny places (train on one, test on the other): the experiment's and the main job's tests
    Preset("test_split", 96, 48, 10, 16.0, rate_hz=10.0, stereo=False,
           places=(PlaceSpec("P1", "straight", (TrajectorySpec("sunny"), TrajectorySpec("snow", ("barrier",)))),
                   PlaceSpec("P2", "straight", (TrajectorySpec("overcast"), TrajectorySpec("night", ("van",)))))),
)}
