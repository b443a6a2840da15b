#!/usr/bin/env python3
"""Validates pipeline files against `dashflow pipeline-schema` with the `jsonschema` package.

usage: check_pipeline_schema.py SCHEMA.json GOOD.yaml... [--bad BAD.yaml...]

Every GOOD file must validate; every BAD file must not (each is a mistake a language server
should underline). Prints one line per file.
"""
import json, sys

import jsonschema
import yaml

schema = json.load(open(sys.argv[1]))
jsonschema.Draft7Validator.check_schema(schema)
validator = jsonschema.Draft7Validator(schema)
args = sys.argv[2:]
split = args.index("--bad") if "--bad" in args else len(args)
good, bad = args[:split], args[split + 1:]
failed = False
for path in good:
    errors = sorted(validator.iter_errors(yaml.safe_load(open(path))), key=lambda e: list(e.path))
    if errors:
        failed = True
        for e in errors[:5]:
            print(f"{path}: {'/'.join(map(str, e.path))}: {e.message}")
    else:
        print(f"{path}: valid")
for path in bad:
    errors = list(validator.iter_errors(yaml.safe_load(open(path))))
    if not errors:
        failed = True
        print(f"{path}: valid, but should not be")
    else:
        best = jsonschema.exceptions.best_match(errors)
        print(f"{path}: refused: {'/'.join(map(str, best.path))}: {best.message}")
sys.exit(1 if failed else 0)
