"""`fourdmesh profiles`: list printer profiles, show one resolved."""

from __future__ import annotations

from ..profile import available_profiles, load_profile, profile_to_yaml, shipped_dir

ORDER = 90


def register(sub) -> None:
    p = sub.add_parser("profiles", help="list printer profiles, or show one resolved",
                       description="List the printer profiles (shipped and in your user folder), "
                                   "or print one with inheritance resolved.")
    p.add_argument("action", nargs="?", choices=["list", "show"], default="list")
    p.add_argument("name", nargs="?", help="profile name or path to a .yaml file (for show)")
    p.set_defaults(func=run)


def run(args) -> int:
    if args.action == "show":
        if not args.name:
            from ..errors import UserError

            raise UserError("profiles show: which profile? e.g. 'fourdmesh profiles show stacker_s4'")
        print(profile_to_yaml(load_profile(args.name)), end="")
        return 0
    shipped = shipped_dir()
    for name, path in available_profiles().items():
        origin = "shipped" if path.parent == shipped else str(path)
        try:
            profile = load_profile(path)
            v = profile.build_volume
            desc = f"{profile.name}: {v.x_mm:g} x {v.y_mm:g} x {v.z_mm:g} mm, {profile.nozzle_diameter_mm:g} mm nozzle"
        except Exception as exc:  # list every profile even when one is broken
            desc = f"BROKEN: {exc}"
        print(f"{name:20s} {desc}  [{origin}]")
    return 0
