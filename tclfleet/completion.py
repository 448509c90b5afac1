"""``tclfleet completion bash|zsh``: a shell completion script generated from the argparse tree.

The script knows every subcommand (at any depth), every visible flag of each, which flags take a
value and the values of those with a closed set of choices; anything else completes file names.
Deprecated spellings of renamed flags are left out (they are accepted, not offered). zsh runs the
same script through ``bashcompinit``.

Install: ``tclfleet completion bash > ~/.local/share/bash-completion/completions/tclfleet``, or
``source <(tclfleet completion zsh)`` in ``~/.zshrc`` (after ``compinit``).
"""

from __future__ import annotations

import argparse
import shlex

from tclbase.cliutil import command

SHELLS = ("bash", "zsh")
EMPTY = '""'   # the case pattern of the top level (no subcommand yet)


def command_tree(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    """``(path, parser)`` of the parser and of every subcommand below it (aliases once, under each name)."""
    yield path, parser
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sub in a.choices.items():
                yield from command_tree(sub, (*path, name))


def _subcommands(parser: argparse.ArgumentParser) -> list[str]:
    return [name for a in parser._actions if isinstance(a, argparse._SubParsersAction) for name in a.choices]


def _visible_options(parser: argparse.ArgumentParser) -> list[argparse.Action]:
    return [a for a in parser._actions if a.option_strings and a.help is not argparse.SUPPRESS]


def _case(name: str, arms: dict[str, str]) -> str:
    body = "".join(f"        {shlex.quote(k) if k else EMPTY}) echo {shlex.quote(v)} ;;\n"
                   for k, v in arms.items() if v)
    return f"{name}() {{\n    case \"$1\" in\n{body}    esac\n}}\n"


def bash_script(parser: argparse.ArgumentParser) -> str:
    """The bash completion script of ``parser`` (its ``prog`` is the command completed)."""
    prog = parser.prog
    fn = "_" + "".join(c if c.isalnum() else "_" for c in prog)
    subs: dict[str, str] = {}
    opts: dict[str, str] = {}
    valued: dict[str, str] = {}
    choices: dict[str, str] = {}
    for path, p in command_tree(parser):
        key = " ".join(path)
        subs[key] = " ".join(_subcommands(p))
        actions = _visible_options(p)
        opts[key] = " ".join(s for a in actions for s in a.option_strings)
        valued[key] = " ".join(s for a in actions if a.nargs != 0 for s in a.option_strings)
        for a in actions:
            if a.nargs != 0 and a.choices:
                for s in a.option_strings:
                    choices[f"{key}|{s}"] = " ".join(str(c) for c in a.choices)
    return f"""# {prog} shell completion, generated from its argparse tree by `{prog} completion bash`
{_case(fn + "_subcommands", subs)}{_case(fn + "_options", opts)}{_case(fn + "_valued", valued)}\
{_case(fn + "_choices", choices)}
{fn}() {{
    if [[ -n ${{ZSH_VERSION-}} ]]; then
        setopt local_options ksh_arrays   # bashcompinit: index COMP_WORDS from 0 as bash does
    fi
    local cur="${{COMP_WORDS[COMP_CWORD]}}" prev="" path="" word i skip=0
    if ((COMP_CWORD > 0)); then
        prev="${{COMP_WORDS[COMP_CWORD-1]}}"
    fi
    # the subcommand path typed so far; skip the value of each flag that takes one
    for ((i = 1; i < COMP_CWORD; i++)); do
        word="${{COMP_WORDS[i]}}"
        if ((skip)); then
            skip=0
        elif [[ $word == -* ]]; then
            if [[ " $({fn}_valued "$path") " == *" $word "* ]]; then
                skip=1
            fi
        elif [[ " $({fn}_subcommands "$path") " == *" $word "* ]]; then
            path="${{path:+$path }}$word"
        fi
    done
    local words
    if ((skip)); then
        words="$({fn}_choices "$path|$prev")"
        if [[ -n $words ]]; then
            COMPREPLY=($(compgen -W "$words" -- "$cur"))
        else
            COMPREPLY=($(compgen -f -- "$cur"))
        fi
    elif [[ $cur == -* ]]; then
        COMPREPLY=($(compgen -W "$({fn}_options "$path")" -- "$cur"))
    else
        words="$({fn}_subcommands "$path")"
        if [[ -n $words ]]; then
            COMPREPLY=($(compgen -W "$words" -- "$cur"))
        else
            COMPREPLY=($(compgen -f -- "$cur"))
        fi
    fi
    return 0
}}
complete -o filenames -F {fn} {prog}
"""


def zsh_script(parser: argparse.ArgumentParser) -> str:
    """The zsh completion: the bash script, run by zsh's ``bashcompinit``."""
    return (f"# {parser.prog} zsh completion: `source <({parser.prog} completion zsh)` after compinit\n"
            "autoload -U +X bashcompinit && bashcompinit\n" + bash_script(parser))


def script(parser: argparse.ArgumentParser, shell: str) -> str:
    return {"bash": bash_script, "zsh": zsh_script}[shell](parser)


def register(sub: argparse._SubParsersAction) -> None:
    p = command(sub, "completion", _completion, "print a shell completion script (bash or zsh)")
    p.add_argument("shell", choices=SHELLS, help="the shell")


def _completion(args: argparse.Namespace) -> int:
    """Print a completion script for the shell, generated from this command's own argument parser:
    subcommands, flags, and the values of flags with a fixed set of them. Install with
    `tclfleet completion bash > ~/.local/share/bash-completion/completions/tclfleet`, or for zsh
    `source <(tclfleet completion zsh)` in ~/.zshrc after compinit."""
    from tclfleet.cli import build_parser

    print(script(build_parser(), args.shell), end="")
    return 0
