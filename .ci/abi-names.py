#!/usr/bin/env python3
"""Checks that the C ABI exposes only nexo's own names.

  .ci/abi-names.py header include/nexo.h   # every macro, type, enum constant and function
  .ci/abi-names.py symbols libnexo.so      # every dynamic symbol the library defines

A header name without the NEXO_/nexo_ prefix can collide with a macro or type of the code
that includes it (a C++ file with its own ROWS or STRIDE); a library symbol without it can
collide at link time or interpose another library's. Exits 1 and lists the offenders.
"""
import re
import subprocess
import sys

PREFIXES = ("NEXO_", "nexo_")
C_WORDS = {
    # keywords and standard types a declaration may use
    "typedef", "struct", "enum", "union", "const", "void", "char", "int", "unsigned",
    "signed", "long", "short", "float", "double", "bool", "_Bool", "extern", "static",
    "inline", "volatile", "restrict", "size_t", "ptrdiff_t", "uintptr_t", "intptr_t",
    "true", "false",
} | {f"{s}int{n}_t" for s in ("", "u") for n in (8, 16, 32, 64)}


def macros(path):
    """Macros the header defines (those of the system headers it includes subtracted)."""
    def defined(src):
        out = subprocess.run(["gcc", "-dM", "-E", "-x", "c", "-"], input=src, text=True,
                             capture_output=True, check=True).stdout
        return {m.group(1) for m in re.finditer(r"^#define (\w+)", out, re.M)}
    text = open(path).read()
    includes = "".join(l + "\n" for l in text.splitlines() if l.startswith("#include"))
    return defined(text) - defined(includes)


def declarations(path):
    """(kind, name) of every file-scope name: typedefs, struct/enum tags, enum constants,
    functions and globals. Parsed from the preprocessed header (comments gone, C mode)."""
    text = "".join(l + "\n" for l in open(path).read().splitlines()
                   if not l.startswith("#include"))
    pre = subprocess.run(["gcc", "-E", "-P", "-x", "c", "-"], input=text, text=True,
                         capture_output=True, check=True).stdout
    pre = re.sub(r'"([^"\\]|\\.)*"', '""', pre)
    tokens = re.findall(r"[A-Za-z_]\w*|[{}();,=\[\]]", pre)
    found = []
    stack = []      # one entry per open brace: "enum" or "other"
    paren = 0
    prev = []       # tokens of the current statement at file scope
    expect_enumerator = False
    function = False  # the current statement declares a function
    for t in tokens:
        if t == "{":
            kind = "enum" if "enum" in prev[-3:] else "other"
            stack.append(kind)
            expect_enumerator = kind == "enum"
            continue
        if t == "}":
            stack.pop()
            continue
        if stack:
            if stack[-1] == "enum":
                if expect_enumerator and re.match(r"[A-Za-z_]", t):
                    found.append(("enum constant", t))
                    expect_enumerator = False
                elif t == ",":
                    expect_enumerator = True
            continue
        # File scope.
        if t == "(":
            paren += 1
            if paren == 1 and prev and re.match(r"[A-Za-z_]", prev[-1]):
                found.append(("function", prev[-1]))
                function = True
            continue
        if t == ")":
            paren -= 1
            continue
        if paren:
            continue
        if t == ";":
            if not function and prev and re.match(r"[A-Za-z_]", prev[-1]):
                found.append(("type or global", prev[-1]))
            prev, function = [], False
            continue
        if prev and prev[-1] in ("struct", "enum", "union") and re.match(r"[A-Za-z_]", t):
            found.append(("tag", t))
        prev.append(t)
    return found


def check_header(path):
    bad = [("macro", m) for m in sorted(macros(path)) if not m.startswith(PREFIXES)]
    bad += [(k, n) for k, n in declarations(path)
            if n not in C_WORDS and not n.startswith(PREFIXES)]
    return sorted(set(bad))


def check_symbols(path):
    out = subprocess.run(["nm", "-D", "--defined-only", path], text=True,
                         capture_output=True, check=True).stdout
    names = [l.split()[-1] for l in out.splitlines() if l.strip()]
    if not names:
        return [("symbol", "<none: not a shared library with an ABI?>")]
    return [("symbol", n) for n in names if not n.startswith("nexo_")]


def main():
    if len(sys.argv) != 3 or sys.argv[1] not in ("header", "symbols"):
        sys.exit(__doc__)
    what, path = sys.argv[1], sys.argv[2]
    bad = check_header(path) if what == "header" else check_symbols(path)
    if bad:
        print(f"{path}: names without the nexo prefix:")
        for kind, name in bad:
            print(f"  {kind}: {name}")
        sys.exit(1)
    print(f"{path}: every {what[:-1] if what == 'symbols' else 'name'} is nexo_/NEXO_-prefixed")


if __name__ == "__main__":
    main()
