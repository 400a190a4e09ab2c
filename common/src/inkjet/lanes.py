"""Lane vectors: one node's block of lanes as a single SIMD value in numba-compiled code.

A sweep does the same arithmetic on every lane of a node (:mod:`inkjet.sweep`). Written as
scalar lane loops, numba leaves it scalar: its SLP vectorizer is off and the loop
vectorizer needs run-time alias checks it declines at a handful of lanes. A
:class:`LaneVector` is an LLVM ``<width x double>`` instead, so every ``+``, ``-`` and
scalar ``*`` on it is one vector instruction (or a few, split to the machine's width),
each lane rounded exactly as the scalar operation would be: plain IEEE ``fadd``, ``fsub``
and ``fmul``, no fast-math flags, so no contraction into FMA and no reassociation.

:func:`load` and :func:`store` move a vector between a flat float64 array and a register
at an element offset, unchecked (:func:`element` a single float64); ``scalar * vector``
scales every lane. The width is a compile-time constant of the caller: numba caches
compiled code by the caller's source file, so the caller, not this module, is where it is
set (and a change here reaches a cached caller only once its cache is cleared).
"""

from __future__ import annotations

import operator
from collections.abc import Iterator

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.core.base import BaseContext
from numba.core.imputils import lower_builtin
from numba.core.typing.templates import AbstractTemplate, Signature, infer_global, signature
from numba.extending import intrinsic, models, register_model


class LaneVector(types.Type):
    """``width`` float64 lanes held as one LLVM vector."""

    def __init__(self, width: int) -> None:
        self.width = width
        super().__init__(name=f"LaneVector({width})")


@register_model(LaneVector)
class _LaneVectorModel(models.PrimitiveModel):
    def __init__(self, dmm: object, fe_type: LaneVector) -> None:
        super().__init__(dmm, fe_type, _llvm(fe_type.width))


def _llvm(width: int) -> ir.VectorType:
    return ir.VectorType(ir.DoubleType(), width)


def _flat_float64(array: types.Type) -> bool:
    return isinstance(array, types.Array) and array.ndim == 1 and array.dtype == types.float64


def _pointer(
    context: BaseContext, builder: ir.IRBuilder, sig: Signature, args: tuple, width: int
) -> ir.Value:
    """The address of ``array[index]`` (the first two arguments) as a pointer to a vector."""
    data = context.make_array(sig.args[0])(context, builder, args[0]).data
    offset = context.cast(builder, args[1], sig.args[1], types.intp)
    element = builder.gep(data, [offset], inbounds=True)
    return builder.bitcast(element, _llvm(width).as_pointer())


@intrinsic
def load(
    typingctx: object, array: types.Type, index: types.Type, width: types.Type
) -> tuple | None:
    """``array[index : index + width]`` (1-D float64, not bounds checked) as a vector.

    ``width`` must be a compile-time constant (a literal or a module-level int).
    """
    if not (_flat_float64(array) and isinstance(width, types.IntegerLiteral)):
        return None
    vector = LaneVector(width.literal_value)

    def codegen(
        context: BaseContext, builder: ir.IRBuilder, sig: Signature, args: tuple
    ) -> ir.Value:
        return builder.load(_pointer(context, builder, sig, args, vector.width), align=8)

    return signature(vector, array, index, width), codegen


@intrinsic
def store(
    typingctx: object, array: types.Type, index: types.Type, value: types.Type
) -> tuple | None:
    """``array[index : index + width] = value`` (1-D float64, not bounds checked)."""
    if not (_flat_float64(array) and isinstance(value, LaneVector)):
        return None

    def codegen(
        context: BaseContext, builder: ir.IRBuilder, sig: Signature, args: tuple
    ) -> ir.Value:
        builder.store(args[2], _pointer(context, builder, sig, args, value.width), align=8)
        return context.get_dummy_value()

    return signature(types.none, array, index, value), codegen


@intrinsic
def element(typingctx: object, array: types.Type, index: types.Type) -> tuple | None:
    """``array[index]`` (1-D float64), not bounds checked and not wrapped around.

    Plain indexing with a signed index tests it for < 0 first; on a hot path with many
    computed indices those tests cost more than the loads.
    """
    if not (_flat_float64(array) and isinstance(index, types.Integer)):
        return None

    def codegen(
        context: BaseContext, builder: ir.IRBuilder, sig: Signature, args: tuple
    ) -> ir.Value:
        data = context.make_array(sig.args[0])(context, builder, args[0]).data
        offset = context.cast(builder, args[1], sig.args[1], types.intp)
        return builder.load(builder.gep(data, [offset], inbounds=True))

    return signature(types.float64, array, index), codegen


@intrinsic
def zeros(typingctx: object, width: types.Type) -> tuple | None:
    """A vector of ``width`` lanes of +0.0 (``width`` a compile-time constant)."""
    if not isinstance(width, types.IntegerLiteral):
        return None
    vector = LaneVector(width.literal_value)

    def codegen(
        context: BaseContext, builder: ir.IRBuilder, sig: Signature, args: tuple
    ) -> ir.Value:
        return cgutils.get_null_value(_llvm(vector.width))

    return signature(vector, width), codegen


@infer_global(operator.add)
@infer_global(operator.sub)
@infer_global(operator.iadd)
@infer_global(operator.isub)
class _Elementwise(AbstractTemplate):
    def generic(self, args: tuple, kws: dict) -> object:
        if len(args) == 2 and isinstance(args[0], LaneVector) and args[0] == args[1]:
            return signature(args[0], *args)
        return None


@infer_global(operator.mul)
class _Scaled(AbstractTemplate):
    def generic(self, args: tuple, kws: dict) -> object:
        if len(args) == 2 and isinstance(args[0], types.Number) and isinstance(args[1], LaneVector):
            return signature(args[1], types.float64, args[1])
        return None


@lower_builtin(operator.add, LaneVector, LaneVector)
@lower_builtin(operator.iadd, LaneVector, LaneVector)
def _add(context: BaseContext, builder: ir.IRBuilder, sig: Signature, args: tuple) -> ir.Value:
    return builder.fadd(*args)


@lower_builtin(operator.sub, LaneVector, LaneVector)
@lower_builtin(operator.isub, LaneVector, LaneVector)
def _sub(context: BaseContext, builder: ir.IRBuilder, sig: Signature, args: tuple) -> ir.Value:
    return builder.fsub(*args)


@lower_builtin(operator.mul, types.float64, LaneVector)
def _scale(context: BaseContext, builder: ir.IRBuilder, sig: Signature, args: tuple) -> ir.Value:
    width = sig.args[1].width
    lanes = cgutils.get_null_value(_llvm(width))
    lanes = builder.insert_element(lanes, args[0], ir.Constant(ir.IntType(32), 0))
    mask = ir.Constant(ir.VectorType(ir.IntType(32), width), [0] * width)
    return builder.fmul(builder.shuffle_vector(lanes, lanes, mask), args[1])


def _row_lanes(
    context: BaseContext, builder: ir.IRBuilder, sig: Signature, args: tuple, width: int
) -> Iterator[tuple[int, ir.Value, ir.Value]]:
    """The array, and per lane its element pointer and whether it is one of the ``count``."""
    array_type = sig.args[0]
    array = context.make_array(array_type)(context, builder, args[0])
    row, col, count = (
        context.cast(builder, value, kind, types.intp)
        for value, kind in zip(args[1:4], sig.args[1:4], strict=True)
    )
    for lane in range(width):
        at = builder.add(col, context.get_constant(types.intp, lane))
        inside = builder.icmp_signed("<", context.get_constant(types.intp, lane), count)
        yield lane, cgutils.get_item_pointer(context, builder, array_type, array, [row, at]), inside


def _row_block(
    context: BaseContext, builder: ir.IRBuilder, sig: Signature, args: tuple, width: int
) -> tuple[ir.Value, ir.Value]:
    """For a C-contiguous array: ``array[row, col]`` as a pointer to a vector, and the mask
    of the lanes that are one of the ``count``."""
    array_type = sig.args[0]
    array = context.make_array(array_type)(context, builder, args[0])
    row, col, count = (
        context.cast(builder, value, kind, types.intp)
        for value, kind in zip(args[1:4], sig.args[1:4], strict=True)
    )
    pointer = cgutils.get_item_pointer(context, builder, array_type, array, [row, col])
    lanes = ir.Constant(ir.VectorType(ir.IntType(64), width), list(range(width)))
    counts = cgutils.get_null_value(ir.VectorType(ir.IntType(64), width))
    counts = builder.insert_element(counts, count, ir.Constant(ir.IntType(32), 0))
    every = ir.Constant(ir.VectorType(ir.IntType(32), width), [0] * width)
    mask = builder.icmp_signed("<", lanes, builder.shuffle_vector(counts, counts, every))
    return builder.bitcast(pointer, _llvm(width).as_pointer()), mask


def _masked(
    builder: ir.IRBuilder, name: str, width: int, result: ir.Type, operands: list
) -> ir.Value:
    """LLVM's ``llvm.masked.load`` or ``.store`` of ``width`` float64: one AVX-512 masked
    move, which neither reads nor writes the lanes outside the mask."""
    kind = ir.FunctionType(result, [operand.type for operand in operands])
    name = f"llvm.masked.{name}.v{width}f64.p0"
    return builder.call(cgutils.get_or_insert_function(builder.module, kind, name), operands)


@intrinsic
def get_lanes(
    typingctx: object,
    array: types.Type,
    row: types.Type,
    col: types.Type,
    count: types.Type,
    width: types.Type,
) -> tuple | None:
    """``array[row, col : col + count]`` (2-D float64, 1 ≤ count ≤ width) as a vector of
    ``width`` lanes, +0.0 past ``count``, with no load past the row's end: a C-contiguous
    array's in one masked load, any other's lane by lane in registers."""
    if not (
        isinstance(array, types.Array)
        and array.ndim == 2
        and array.dtype == types.float64
        and isinstance(width, types.IntegerLiteral)
    ):
        return None
    vector = LaneVector(width.literal_value)

    def codegen(
        context: BaseContext, builder: ir.IRBuilder, sig: Signature, args: tuple
    ) -> ir.Value:
        lanes = cgutils.get_null_value(_llvm(vector.width))
        if sig.args[0].layout == "C":
            pointer, mask = _row_block(context, builder, sig, args, vector.width)
            align = ir.Constant(ir.IntType(32), 8)
            return _masked(builder, "load", vector.width, lanes.type, [pointer, align, mask, lanes])
        first = None
        for lane, pointer, inside in _row_lanes(context, builder, sig, args, vector.width):
            first = first or pointer  # lane 0 is always inside: read it again past count
            value = builder.load(builder.select(inside, pointer, first))
            value = builder.select(inside, value, context.get_constant(types.float64, 0.0))
            lanes = builder.insert_element(lanes, value, ir.Constant(ir.IntType(32), lane))
        return lanes

    return signature(vector, array, row, col, count, width), codegen


@intrinsic
def put_lanes(
    typingctx: object,
    array: types.Type,
    row: types.Type,
    col: types.Type,
    count: types.Type,
    value: types.Type,
) -> tuple | None:
    """``array[row, col : col + count] = value[:count]`` (2-D float64, not bounds checked):
    a C-contiguous array's in one masked store, any other's lane by lane."""
    if not (isinstance(array, types.Array) and array.ndim == 2 and isinstance(value, LaneVector)):
        return None

    def codegen(
        context: BaseContext, builder: ir.IRBuilder, sig: Signature, args: tuple
    ) -> ir.Value:
        if sig.args[0].layout == "C":
            pointer, mask = _row_block(context, builder, sig, args, value.width)
            align = ir.Constant(ir.IntType(32), 8)
            _masked(builder, "store", value.width, ir.VoidType(), [args[4], pointer, align, mask])
            return context.get_dummy_value()
        for lane, pointer, inside in _row_lanes(context, builder, sig, args, value.width):
            with builder.if_then(inside, likely=True):
                lane_index = ir.Constant(ir.IntType(32), lane)
                builder.store(builder.extract_element(args[4], lane_index), pointer)
        return context.get_dummy_value()

    return signature(types.none, array, row, col, count, value), codegen
