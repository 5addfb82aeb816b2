"""The register map as a Markdown page (docs/reference/registers.md is generated from this)."""

from __future__ import annotations

import math

from hc900.registers import RegisterMap, Table

_TABLE_TITLES = {
    Table.HOLDING: "Holding registers (FC03 read; FC16 write, FC06 for 16-bit integers)",
    Table.INPUT: "Input registers (FC04 read)",
    Table.COIL: "Digital outputs / coils (FC01 read, FC05 write)",
    Table.DISCRETE: "Digital inputs (FC02 read)",
}


def _num(x: float) -> str:
    if math.isinf(x):
        return ""
    return f"{x:g}"


def render_markdown(regmap: RegisterMap) -> str:
    """One table per Modbus table, tags in address order, with the areas that hold them."""
    lines = [
        "# Register map",
        "",
        "Generated from `hc900.registers` by `plc-emulator registers --markdown`; do not edit.",
        "Addresses are 0-based protocol addresses in hex (the HC900 manual's register number is",
        "the address + 1). 32-bit values take two registers in the configured word order",
        "(FP B by default). A write outside a tag's range, NaN or inf is refused with",
        "exception 03;",
        "a write to a read-only tag with exception 02. Unmapped addresses inside an area read 0.",
        "",
        "## Areas",
        "",
        "| area | table | from | to |",
        "|---|---|---|---|",
    ]
    for a in regmap.areas:
        lines.append(f"| {a.name} | {a.table} | 0x{a.start:04X} | 0x{a.end:04X} |")
    for table in Table:
        tags = sorted(regmap.in_table(table), key=lambda t: t.address)
        if not tags:
            continue
        lines += [
            "",
            f"## {_TABLE_TITLES[table]}",
            "",
            "| address | tag | type | access | unit | range | description |",
            "|---|---|---|---|---|---|---|",
        ]
        for t in tags:
            rng = f"{_num(t.lo)} .. {_num(t.hi)}" if t.writable else ""
            lines.append(
                f"| 0x{t.address:04X} | `{t.name}` | {t.type} | {t.access} | {t.unit} | {rng} | "
                f"{t.description} |"
            )
    return "\n".join(lines) + "\n"
