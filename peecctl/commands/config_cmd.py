"""``peecctl config show``: print the resolved configuration."""

from __future__ import annotations

import typer

from peecctl.commands._common import (
    ConfigFile,
    JsonFlag,
    SetOverrides,
    print_json,
    render,
    resolve_config,
)
from peecctl.core.foundation.config import describe, to_dict

app = typer.Typer(help="Inspect the configuration.", no_args_is_help=True)


@app.command("show")
def show(config: ConfigFile = None, set_: SetOverrides = None, as_json: JsonFlag = False) -> None:
    """Print the resolved config: SPEC's defaults, then --config FILE, then each --set."""
    cfg = resolve_config(config, set_)
    if as_json:
        print_json(to_dict(cfg))
        return
    rows = [{"key": k, "value": v, "meaning": doc} for k, v, doc in describe(cfg)]
    render(rows, as_json=False, title="peecctl config")
