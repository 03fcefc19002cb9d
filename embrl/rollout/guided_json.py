"""JSON-schema-guided decoding for the hf engine: xgrammar's transformers logits processor (vLLM's structured
outputs use the same library), one compiled grammar per (tokenizer, schema) and a fresh processor per generate."""

from __future__ import annotations

import json
from typing import Any, Dict, List, Optional

# keys in the schema's order (as EmbodiedBench's guide), no free whitespace: a small model could spend its budget on it
GRAMMAR_OPTIONS = dict(any_whitespace=False, strict_mode=True)


def schema_grammar(schema: dict) -> str:
    """The schema as the EBNF grammar both engines decode under (vLLM takes it as a `grammar` request, so its JSON
    options, which differ in separators, never apply)."""
    import xgrammar as xgr

    return str(xgr.Grammar.from_json_schema(json.dumps(schema), **GRAMMAR_OPTIONS))


class GuidedJSON:
    def __init__(self, tokenizer: Any, vocab_size: int, stop_token_ids: List[int]):
        import xgrammar as xgr

        self._xgr = xgr
        info = xgr.TokenizerInfo.from_huggingface(tokenizer, vocab_size=vocab_size, stop_token_ids=stop_token_ids or None)
        self._compiler = xgr.GrammarCompiler(info)
        self._compiled: Dict[str, Any] = {}

    def processor(self, schema: Optional[dict]):
        """A logits processor constraining every sequence of one generate call to the schema (None: no constraint)."""
        if schema is None:
            return None
        key = json.dumps(schema, sort_keys=True)
        if key not in self._compiled:
            self._compiled[key] = self._compiler.compile_json_schema(schema, **GRAMMAR_OPTIONS)
        from xgrammar.contrib.hf import LogitsProcessor

        return LogitsProcessor(self._compiled[key])
