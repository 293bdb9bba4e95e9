"""``asfm schemas export DIR``: JSON Schema of every wire message."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("schemas", help="wire-schema tools")
    s = p.add_subparsers(dest="schemas_command", metavar="ACTION", required=True)
    e = s.add_parser("export", help="write one JSON Schema file per wire message",
                     epilog="examples:\n  asfm schemas export schemas-json/\n")
    e.add_argument("dir", help="output folder (created)")
    e.set_defaults(func=_export)


def _export(args) -> int:
    from asfm.schemas.export import export_json_schemas

    for path in export_json_schemas(args.dir):
        print(path)
    return 0
