"""sac.precision="bf16": products of bf16-rounded inputs accumulated in float32, against a
float64 reference of the same rounded inputs and against float32; a backward pass made only of
plain (untransposed) products; the same parameters in either precision."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hipjax
from hipjax import algorithms, conv, networks
from hipjax.bench.measure import transposed_sizes
from hipjax.config import ConfigError
from hipjax.precision import bf16_matmul, transposes_the_cotangent, weight_gradient_transposes_the_cotangent


def _rounded(x) -> np.ndarray:
    return np.asarray(jnp.asarray(x).astype(jnp.bfloat16).astype(jnp.float32), np.float64)


# (x's shape, w's outputs). The first, 120 rows through 96 -> 24: the input gradient transposes
# the weight, the weight gradient the cotangent and its output. The second, 16 rows through
# 96 -> 80: the input gradient transposes the cotangent and its output, the weight gradient x.
BOTH_GRADIENT_SIDES = [((3, 40, 96), 24), ((2, 8, 96), 80)]


def _sides(rows, inputs, outputs) -> tuple[bool, bool]:
    return (transposes_the_cotangent(rows, inputs, outputs),
            weight_gradient_transposes_the_cotangent(rows, inputs, outputs))


@pytest.mark.parametrize("x_shape, outputs", BOTH_GRADIENT_SIDES)
def test_bf16_matmul_and_its_gradients_are_float32_sums_of_bf16_rounded_products(x_shape, outputs):
    rows, inputs = int(np.prod(x_shape[:-1])), x_shape[-1]
    assert _sides(rows, inputs, outputs) == ((False, True) if outputs == 24 else (True, False))
    k = jax.random.split(jax.random.PRNGKey(0), 3)
    x, w = jax.random.normal(k[0], x_shape), jax.random.normal(k[1], (inputs, outputs))
    g = jax.random.normal(k[2], x_shape[:-1] + (outputs,))
    y, vjp = jax.vjp(bf16_matmul, x, w)
    dx, dw = vjp(g)
    assert y.dtype == dx.dtype == dw.dtype == jnp.float32 and dx.shape == x.shape and dw.shape == w.shape
    xr, wr, gr = _rounded(x), _rounded(w), _rounded(g)
    # Exact but for float32 accumulation: relative 1e-5 of the products' magnitude.
    np.testing.assert_allclose(y, xr @ wr, rtol=0, atol=1e-5 * (np.abs(xr) @ np.abs(wr)).max())
    np.testing.assert_allclose(dx, gr @ wr.T, rtol=0, atol=1e-4)
    np.testing.assert_allclose(dw, np.einsum("nk,nm->km", xr.reshape(-1, inputs), gr.reshape(-1, outputs)), rtol=0,
                               atol=1e-3)
    # And not float32's: the rounding is there (bf16 keeps 8 bits of mantissa).
    exact = np.asarray(x, np.float64) @ np.asarray(w, np.float64)
    assert 1e-4 < np.abs(np.asarray(y) - exact).max() / np.abs(exact).max() < 2e-2
    with pytest.raises(TypeError, match="float32"):
        bf16_matmul(x.astype(jnp.bfloat16), w)


@pytest.mark.parametrize("x_shape, outputs", BOTH_GRADIENT_SIDES)
def test_the_bf16_gradients_transpose_the_smaller_side(x_shape, outputs, monkeypatch):
    """XLA's CPU transposes cost about the same per element whatever the dtype, and at the paper's
    width the weight (1024 x 1024) is 8x the cotangent (128 x 1024). The compiled VJP's input
    gradient transposes w or, where that is larger, the cotangent and the product's output; its
    weight gradient x or, where that is larger, the cotangent and its output. With both choices
    forced to the weight's and x's sides it transposes w and x."""
    rows, inputs = int(np.prod(x_shape[:-1])), x_shape[-1]
    x, w, g = jnp.ones(x_shape), jnp.ones((inputs, outputs)), jnp.ones(x_shape[:-1] + (outputs,))

    def transposed():      # a fresh function each time: jit would reuse the first trace
        return transposed_sizes(jax.jit(lambda *a: jax.vjp(bf16_matmul, *a[:2])[1](a[2])).lower(x, w, g)
                                 .compile().as_text())

    input_side, weight_side = _sides(rows, inputs, outputs)
    expected = ([rows * outputs, rows * inputs] if input_side else [inputs * outputs]) + \
        ([rows * outputs, inputs * outputs] if weight_side else [rows * inputs])
    assert transposed() == sorted(expected)
    monkeypatch.setattr(hipjax.precision, "transposes_the_cotangent", lambda n, k, m: False)
    monkeypatch.setattr(hipjax.precision, "weight_gradient_transposes_the_cotangent", lambda n, k, m: False)
    assert transposed() == sorted([rows * inputs, inputs * outputs])


def _transposes_in_loop_body(hlo: str) -> int:
    """Transposes computed inside the body of the (one) while loop of an optimised HLO: in the
    body itself or in a fusion it calls."""
    computations = dict(re.findall(r"^(?:ENTRY )?%(\S+) .*?\{\n(.*?)\n\}", hlo, re.S | re.M))
    body = computations[re.search(r" while\(.*?body=%([\w.\-]+)", hlo).group(1)]
    called = [computations[name] for name in re.findall(r"calls=%([\w.\-]+)", body)]
    return sum(text.count(" transpose(") for text in [body, *called])


def test_the_benchs_product_rows_transpose_the_weight_in_every_step():
    """A bench row of the materialised `g @ w.T` must pay for the weight's transpose in every step, as
    the update does. With a constant weight XLA folds the transpose at compile time, and with an
    argument that is the same in every step it hoists it out of the loop (both checked here)."""
    from hipjax.bench import precision as bench_precision

    layout = "g @ w.T, transpose materialised"
    run, state, _ = bench_precision._product_scan(layout, 64, 16, jnp.bfloat16, jax.random.PRNGKey(0))
    assert _transposes_in_loop_body(run.lower(state).compile().as_text()) >= 1
    _, (x, w, g) = state

    def hoisted(acc, w):      # w as an argument, unchanged in every step
        return jax.lax.scan(lambda a, _: (a + bench_precision._product(layout, x, w, g).sum(), None), acc,
                            None, length=4)[0]

    assert _transposes_in_loop_body(jax.jit(hoisted).lower(state[0], w).compile().as_text()) == 0


def _mlp_loss(precision, outputs=3):
    mlp = networks.MLP((64, 64), outputs, precision=precision)

    def loss(params, x, y):
        return jnp.mean((mlp.apply(params, x) - y) ** 2)

    return mlp, loss


def test_an_mlp_in_bf16_has_float32_parameters_and_gradients_within_bf16_tolerance_of_float32():
    k = jax.random.split(jax.random.PRNGKey(1), 3)
    x, y = jax.random.normal(k[0], (256, 17)), jax.random.normal(k[1], (256, 3))
    mlp32, loss32 = _mlp_loss("f32")
    mlp16, loss16 = _mlp_loss("bf16")
    # Jitted here and below: eagerly, each is ~100s of op compiles.
    params, params16 = jax.jit(mlp32.init)(k[2], x), jax.jit(mlp16.init)(k[2], x)
    # The same tree (names, shapes, init): a checkpoint reads in either precision.
    assert jax.tree.structure(params) == jax.tree.structure(params16)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(params16)):
        np.testing.assert_array_equal(a, b)
    g32, g16 = jax.jit(jax.grad(loss32))(params, x, y), jax.jit(jax.grad(loss16))(params, x, y)
    # bf16 keeps 8 significant bits (relative rounding 2^-9 = 0.2%). On random targets the
    # gradient is a sum of terms that mostly cancel, so the error grows layer by layer going
    # back: measured 0.1-0.4% at the last layer and 1-5% at the first over three seeds. A wrong
    # product (a transposed factor, a lost term) is off by O(1).
    errors = [np.linalg.norm(a - b) / np.linalg.norm(a) for a, b in zip(jax.tree.leaves(g32), jax.tree.leaves(g16))]
    assert all(b.dtype == jnp.float32 for b in jax.tree.leaves(g16))
    assert all(0 < e < 0.08 for e in errors) and max(errors[-2:]) < 0.01, errors


def _dots(hlo: str) -> list[tuple[str, str, str, str]]:
    """(lhs_batch, lhs_contracting, rhs_batch, rhs_contracting) of every dot in optimised HLO."""
    out = []
    for line in hlo.splitlines():
        if " dot(" not in line:
            continue
        dims = {name: re.search(rf"{name}=\{{([\d,]*)\}}", line) for name in
                ("lhs_batch_dims", "lhs_contracting_dims", "rhs_batch_dims", "rhs_contracting_dims")}
        out.append(tuple(m.group(1) if m else "" for m in dims.values()))
    return out


def _transposed(dot) -> bool:
    """A dot is plain when lhs contracts its last dim and rhs its first after the batch dims
    (our products are [.., N, K] @ [.., K, M])."""
    lhs_batch, lhs_c, _rhs_batch, rhs_c = dot
    nb = len([d for d in lhs_batch.split(",") if d])
    return lhs_c != str(nb + 1) or rhs_c != str(nb)


@pytest.mark.parametrize("seeds", [None, 2])
def test_the_bf16_backward_pass_is_made_of_plain_products(seeds):
    """XLA's CPU backend sends only [N, K] @ [K, M] to its fast bf16 kernels; autodiff's own
    backward pass of f32 has transposed ones (the check finds them there)."""
    x, y = jnp.ones((128, 17)), jnp.ones((128, 3))
    for precision, want_transposed in (("bf16", False), ("f32", True)):
        mlp, loss = _mlp_loss(precision)
        params = mlp.init(jax.random.PRNGKey(0), x)
        grad = jax.grad(loss)
        args = (params, x, y)
        if seeds:
            grad = jax.vmap(grad)
            args = jax.tree.map(lambda a: jnp.stack([a] * seeds), args)
        dots = _dots(jax.jit(grad).lower(*args).compile().as_text())
        if not dots:
            pytest.skip("this backend rewrote every product into a library call; no dot left to read")
        assert any(map(_transposed, dots)) == want_transposed, (precision, dots)


def _dot_operand_dtypes(hlo: str) -> list[tuple[str, str]]:
    """The (lhs, rhs) dtypes of every dot in optimised HLO, fused ones included: "f32" for a bf16
    product means XLA converted its inputs to float32 ahead of it."""
    dtypes = {m.group(1): m.group(2) for m in re.finditer(r"%(\S+) = (\w+)\[", hlo)}
    return [tuple(dtypes.get(a.strip().lstrip("%"), "?") for a in m.group(1).split(","))
            for m in re.finditer(r" dot\(([^)]*)\)", hlo)]


def _barrier_on_the_transpose(a):
    """The materialised transpose as it was first written (the barrier holds the transposed array)."""
    return jax.lax.optimization_barrier(jnp.swapaxes(a, -1, -2))


@pytest.mark.parametrize("seeds, rows", [(None, 128), (2, 128), (None, 16)])
def test_the_bf16_backward_products_read_bf16_where_the_forward_ones_do(seeds, rows, monkeypatch):
    """XLA's CPU backend converts a bf16 product's inputs to float32 where it has no bf16 kernel for
    it: every product on a CPU without bf16 units, and, on one with them, a product whose operand
    it sees in a transposed layout. The backward pass must keep what the forward pass gets. The
    first form of the materialised transpose did not (its backward products read float32 on a
    Xeon with AMX); on such a CPU this test checks that it is caught. (Matrix-vector products, a
    layer of 1 to 3 outputs, are converted whatever the layout; they cost nothing next to the rest.)
    With 16 rows the hidden layer's input gradient transposes the cotangent, not the weight."""
    x, y = jnp.ones((rows, 17)), jnp.ones((rows, 8))
    mlp, loss = _mlp_loss("bf16", outputs=8)
    params = mlp.init(jax.random.PRNGKey(0), x)

    def compiled_dtypes():
        grad, args = jax.grad(loss), (params, x, y)
        if seeds:
            grad = jax.vmap(grad)
            args = jax.tree.map(lambda a: jnp.stack([a] * seeds), args)
        return _dot_operand_dtypes(jax.jit(grad).lower(*args).compile().as_text())

    def forward_dtypes():
        return set(_dot_operand_dtypes(jax.jit(mlp.apply).lower(params, x).compile().as_text()))

    dtypes, forward = compiled_dtypes(), forward_dtypes()
    if not dtypes:
        pytest.skip("this backend rewrote every product into a library call; no dot left to read")
    assert len(forward) == 1 and set(dtypes) == forward, (forward, dtypes)
    if forward == {("bf16", "bf16")}:
        monkeypatch.setattr(hipjax.precision, "materialised_transpose", _barrier_on_the_transpose)
        assert ("f32", "f32") in compiled_dtypes()


def test_a_pixel_encoder_in_bf16_has_the_gradients_of_autodiff_through_bf16_convolutions():
    """The patches kernel gradient in bf16 against autodiff of lax.conv on the same bf16 inputs
    (the reference: the same rounding of the forward pass), and both near float32. LayerNorm
    and tanh after the convolutions amplify the rounding: 2-9% from float32 was measured over
    three seeds, against <1% between the two bf16 formulations."""
    k = jax.random.split(jax.random.PRNGKey(2), 2)
    obs = jax.random.randint(k[0], (8, 20, 20, 6), 0, 256).astype(jnp.uint8)
    encoders = {(g, p): networks.PixelEncoder(8, 2, 10, g, p) for g in ("patches", "lax") for p in ("f32", "bf16")}
    params = jax.jit(encoders["lax", "f32"].init)(k[1], obs)     # jitted: eagerly, hundreds of op compiles
    grads = {name: jax.tree.leaves(jax.jit(jax.grad(lambda p, e=e: jnp.sum(e.apply(p, obs) ** 2)))(params))
             for name, e in encoders.items()}
    rel = lambda a, b: [np.linalg.norm(x - y) / np.linalg.norm(x) for x, y in zip(grads[a], grads[b])]
    assert max(rel(("lax", "bf16"), ("patches", "bf16"))) < 0.02
    assert all(0 < e < 0.15 for e in rel(("patches", "f32"), ("patches", "bf16")))
    with pytest.raises(ValueError, match="unknown convolution gradient"):
        conv.conv2d(jnp.ones((1, 5, 5, 1)), jnp.ones((3, 3, 1, 1)), gradient="fft", precision="bf16")


def _conv_float64(x, kernel, g, stride):
    """A VALID convolution's kernel and input gradients in float64 loops over the kernel's taps."""
    kh, kw = kernel.shape[:2]
    ho, wo = g.shape[1:3]
    dk, dx = np.zeros(kernel.shape), np.zeros(x.shape)
    for i in range(kh):
        for j in range(kw):
            window = (slice(None), slice(i, i + stride * (ho - 1) + 1, stride),
                      slice(j, j + stride * (wo - 1) + 1, stride))
            dk[i, j] = np.einsum("nhwc,nhwo->co", x[window], g)
            dx[window] += np.einsum("nhwo,co->nhwc", g, kernel[i, j])
    return dk, dx


@pytest.mark.parametrize("stride", [1, 2])
def test_the_bf16_kernel_gradient_transposes_the_cotangent_not_the_patches(stride, monkeypatch):
    """The patches (kh·kw·C columns) are 9x larger than the cotangent (O) in the encoder's 3x3
    convolutions of 32 filters; the bf16 kernel gradient transposes the cotangent and the small
    [O, kh·kw·C] output. Either way the gradients are float32 sums of the bf16-rounded inputs'
    products (a float64 reference), and the patches are never transposed but where forced."""
    k = jax.random.split(jax.random.PRNGKey(3), 3)
    x, kernel = jax.random.normal(k[0], (4, 11, 11, 8)), jax.random.normal(k[1], (3, 3, 8, 8))
    y = conv.conv2d(x, kernel, stride, precision="bf16")
    g = jax.random.normal(k[2], y.shape)
    n, ho, wo, _ = y.shape
    rows, columns = n * ho * wo, 9 * 8
    dk_want, dx_want = _conv_float64(_rounded(x), _rounded(kernel), _rounded(g), stride)

    def gradients_and_transposes():     # a fresh function each time: jit would reuse the first trace
        f = jax.jit(lambda a, b, c: jax.vjp(lambda u, v: conv.conv2d(u, v, stride, precision="bf16"), a, b)[1](c))
        return f(x, kernel, g), transposed_sizes(f.lower(x, kernel, g).compile().as_text())

    for forced in (False, True):
        if forced:
            monkeypatch.setattr(hipjax.precision, "weight_gradient_transposes_the_cotangent", lambda n, k, m: False)
        (dx, dk), transposed = gradients_and_transposes()
        np.testing.assert_allclose(dk, dk_want, rtol=0, atol=1e-4 * np.abs(dk_want).max())
        np.testing.assert_allclose(dx, dx_want, rtol=0, atol=1e-4 * np.abs(dx_want).max())
        assert (rows * columns in transposed) == forced, transposed
        assert (rows * 8 in transposed) == (not forced), transposed


def test_precision_reaches_every_agents_networks_and_unknown_values_are_refused():
    with pytest.raises(ConfigError, match=r"sac.precision.*bf16"):
        hipjax.SACConfig(precision="fp8")
    from hipjax import presets

    env = algorithms.EnvSpec((5,), jnp.float32, 1, 500)
    for algo in algorithms.ALGOS:
        cfg = presets.preset("cpu", env="cartpole_swingup_v0", algo=algo, **{"sac.precision": "bf16"})
        algo_ = algorithms.make(cfg, env, (1, 2, 5, 6))
        agent = jax.eval_shape(algo_.init, jax.random.PRNGKey(0))
        batch = jax.eval_shape(lambda: _batch(algo_, cfg))
        jaxpr = jax.make_jaxpr(algo_.update)(agent, batch, jax.random.PRNGKey(0), jnp.int32(0))
        dots = list(_dot_generals(jaxpr))
        # Forward and backward, every product of every network reads bf16. The gradient
        # combiners' task weightings (GradNorm's w [T] · g [T, ...]) are optimiser state and
        # stay float32.
        network = [e for e in dots if e.invars[0].aval.ndim >= 2]
        assert len(network) > 10, algo
        assert {str(e.invars[0].aval.dtype) for e in network} == {"bfloat16"}, algo
        assert all(e.invars[0].aval.shape == (4,) for e in dots if e not in network), algo


def _dot_generals(jaxpr):
    """Every dot_general equation of a (closed) jaxpr, sub-jaxprs (scan, cond, jit) included."""
    jaxpr = getattr(jaxpr, "jaxpr", jaxpr)
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "dot_general":
            yield eqn
        for value in eqn.params.values():
            for sub in value if isinstance(value, (tuple, list)) else (value,):
                if hasattr(sub, "eqns") or hasattr(getattr(sub, "jaxpr", None), "eqns"):
                    yield from _dot_generals(sub)


def _batch(algo, cfg):
    from hipjax.bench.measure import random_batch

    spec = jax.ShapeDtypeStruct((5,), jnp.float32)
    batch = random_batch(jax.random.PRNGKey(0), (4, 8), spec, 1, (1, 2, 5, 6))
    return algo.random_batch(jax.random.PRNGKey(1), batch) if algo.random_batch else batch


def test_bf16_on_a_cpu_without_bf16_units_and_bf16_pixel_agents_are_warned_about(monkeypatch):
    from hipjax import precision, trainer

    config = hipjax.Config(env=hipjax.EnvConfig(name="cartpole_swingup_v0"), sac=hipjax.SACConfig(precision="bf16"))
    monkeypatch.setattr(precision, "cpu_bf16_units", lambda: ())
    assert any("without bf16 matrix units" in w for w in trainer.schedule_warnings(config))
    monkeypatch.setattr(precision, "cpu_bf16_units", lambda: ("amx_bf16",))
    assert not any("bf16" in w for w in trainer.schedule_warnings(config))
    assert not any("bf16" in w for w in trainer.schedule_warnings(hipjax.replace(config, **{"sac.precision": "f32"})))
    # Pixel agents' updates run slower in bf16 even with the units (experiments/pixel_update_precision.py).
    pixels = hipjax.replace(config, **{"env.obs": "pixels"})
    assert any("pixel updates run slower than in f32" in w for w in trainer.schedule_warnings(pixels))
    assert not any("bf16" in w for w in trainer.schedule_warnings(hipjax.replace(pixels, **{"sac.precision": "f32"})))
