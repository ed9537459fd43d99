"""Concepts and textual inversion: the T5 input-embedding override, the denoising loss, the concept file and its
identities, the real-snapshot path (torch-written random snapshots, checked against transformers' ``inputs_embeds``),
``python -m posealign_jax.invert`` and ``run --concept``, and their bad input (one line, exit 2).

The tiny priors are the random bundle of ``test_run_cli`` (16², the shipped tiny vocabularies); the real path is the
random snapshots of ``test_pipeline``; references are drawn ellipses on transparent PNGs. The slow tests run the CLI job
with a concept (zero steps, then 1 + 1 steps with a blend of it).
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from posealign_jax import guidance as g
from posealign_jax import invert, metrics, priors
from posealign_jax import pipeline as pl
from test_pipeline import snapshots  # noqa: F401 (the module fixture: torch-written random IF + CLIP snapshots)
from test_run_cli import build_bundle, main, one_error_line, write_uv_obj

#: The inversion of the tests, in the library and through the CLI: one step, compiled once per test session.
CONFIG = g.InversionConfig(learning_rate=0.05, batch_size=2, templates=("{}",))  # the snapshots' T5 reads 8 tokens
N_REFS = 4


def _reference_pngs(folder, n: int, size: int) -> list:
    """``n`` RGBA PNGs: a coloured ellipse on a transparent background."""
    from PIL import ImageDraw

    paths = []
    for i in range(n):
        im = Image.new("RGBA", (size + 8 * i, size), (0, 0, 0, 0))
        ImageDraw.Draw(im).ellipse((2 + 2 * i, 3, size - 3, size - 2 - i), fill=(90 + 40 * i, 120, 200 - 30 * i, 255))
        paths.append(folder / f"ref_{i}.png")
        im.save(paths[-1])
    return paths


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """The random tiny bundle, a small mesh, and reference PNGs."""
    root = tmp_path_factory.mktemp("inversion")
    return {"root": root, "bundle": build_bundle(root / "bundle"), "mesh": write_uv_obj(root / "creature.obj"),
            "images": _reference_pngs(root, N_REFS, 40)}


@pytest.fixture(scope="module")
def tiny(files):
    with pytest.warns(priors.TrialPriorsWarning):  # a random bundle
        return priors.load(files["bundle"])


@pytest.fixture(scope="module")
def real(snapshots):  # noqa: F811
    """The torch-written random IF root (T5 of transformers' layout, a 64-token SentencePiece) and CLIP, as a run loads them."""
    return pl.load_priors(diffusion=snapshots[0], clip=snapshots[1])


@pytest.fixture(scope="module")
def tiny_concept(files, tiny):
    """A concept for the random tiny bundle, written directly (its vector: the word "elephant"'s embedding)."""
    t5 = tiny.text_encoder
    c = g.Concept("elephant-ref", g.init_vector(t5, "elephant")[None], g.text_encoder_identity(t5),
                  clip_image=np.asarray(g.clip_text_features(tiny.clip, ["an elephant"]))[0], clip=g.clip_identity(tiny.clip))
    return g.save_concept(files["root"] / "tiny-elephant.safetensors", c)


def test_the_override_at_the_placeholder_with_the_init_words_embedding_is_the_plain_encoding(real):
    """On the snapshots' T5 (a SentencePiece of 28 pieces, "▁a" one of them): "<x>" with the vector of "a" is "a"."""
    t5 = real.text_encoder
    word = g.init_vector(t5, "a")
    assert [t5.tokenizer.piece(i) for i in t5.tokenizer.pieces("a")] == ["▁a"]  # one piece: exactly its row
    np.testing.assert_array_equal(word, np.asarray(t5.params["shared"]["embedding"])[t5.tokenizer.pieces("a")[0]])
    c = g.Concept("x", word[None], g.text_encoder_identity(t5))
    texts = ["a <x>, a pig", "<x> pig", "a <x>"]
    plain = [t.replace("<x>", "a") for t in texts]
    ids, mask = t5.tokenize(plain)
    want = np.asarray(t5.encode(ids, mask))
    tokens = g.concept_tokens(t5.tokenizer, texts, {"x": c})
    assert (tokens.slots >= 0).sum(1).tolist() == [1, 1, 1] and (tokens.ids[tokens.slots >= 0] == t5.tokenizer.unk_token_id).all()
    np.testing.assert_array_equal(tokens.mask, mask)
    np.testing.assert_array_equal(np.asarray(g.encode_with_concepts(t5, tokens, jnp.asarray(c.vectors))), want)  # exact
    np.testing.assert_allclose(g.encode_texts(t5, texts, {"x": c}), want, atol=1e-5)  # jitted
    # another vector changes the states at every position (attention), a text without a placeholder not at all
    other = g.Concept("x", g.init_vector(t5, "pig")[None], c.text_encoder)
    moved = g.encode_texts(t5, [texts[0], plain[0], "a pig"], {"x": other})
    assert np.abs(moved[0] - want[0]).min(axis=-1)[: int(mask[0].sum())].min() > 0
    np.testing.assert_allclose(moved[1], want[0], atol=1e-5)


def test_placeholders_are_parsed_and_a_missing_or_malformed_one_named():
    assert g.placeholders("a <elephant-ref> and <b.2>") == ("elephant-ref", "b.2")
    assert g.placeholders("a < b > c") == ()
    for text, message in (("a <>", "not a concept name"), ("a <-x>", "not a concept name")):
        with pytest.raises(g.ConceptError, match=message):
            g.placeholders(text)
    with pytest.raises(g.ConceptError, match="no concept of that name"):
        g.concept_tokens(None, ["a <y>"], {"x": 1})
    for bad in ("", "has space", "-lead", "x" * 65, "a/b"):
        with pytest.raises(g.ConceptError, match="concept name"):
            g.check_name(bad)


def test_the_denoising_loss_decreases_over_a_few_adam_steps_on_a_fixed_batch(real):
    """Only the placeholder's vector moves: Adam steps on one fixed batch (the same key every step: the same
    references, prompts, timesteps and noise), on the random snapshots. A random U-Net barely listens to its text, so
    the loss moves little, but it must move down at every step."""
    t5, unet = real.text_encoder, real.unet
    x0 = jax.random.uniform(jax.random.PRNGKey(0), (N_REFS, real.resolution, real.resolution, 3), minval=-1.0, maxval=1.0)
    tokens = tuple(jnp.asarray(a) for a in g.template_tokens(t5, "x", CONFIG))
    opt, step = g.make_inversion_step(unet, t5, jnp.asarray(real.schedule.alphas_cumprod), x0, tokens, config=CONFIG)
    table = jnp.asarray(g.init_vector(t5, "animal"))[None]
    state = g.InversionState(table, opt.init(table), jnp.zeros((), jnp.int32))
    losses = []
    for _ in range(12):
        state, loss = step(state, jax.random.PRNGKey(3))
        losses.append(float(loss))
    assert int(state.step) == 12 and np.abs(np.asarray(state.table) - np.asarray(table)).max() > 0.1
    assert all(b < a for a, b in zip(losses, losses[1:])), losses
    assert losses[-1] < losses[0] - 2e-3, losses


def test_a_concept_file_round_trips_and_is_refused_for_another_prior_or_clip(tiny, real, tmp_path):
    t5 = tiny.text_encoder
    rng = np.random.default_rng(0)
    c = g.Concept("elephant-ref", rng.normal(size=(2, t5.config.d_model)).astype(np.float32), g.text_encoder_identity(t5),
                  clip_image=rng.normal(size=16).astype(np.float32), clip=g.clip_identity(tiny.clip), info={"steps": 3})
    path = g.save_concept(tmp_path / "c.safetensors", c)
    back = g.load_concept(path)
    assert (back.name, back.text_encoder, back.clip, dict(back.info)) == (c.name, c.text_encoder, c.clip, {"steps": 3})
    np.testing.assert_array_equal(back.vectors, c.vectors)
    np.testing.assert_array_equal(back.clip_image, c.clip_image)
    np.testing.assert_allclose(np.linalg.norm(back.clip_target), 1.0, rtol=1e-6)
    assert g.check_concept(back, text_encoder=t5, clip=tiny.clip) is back
    # the identity is the config and the vocabulary: a T5 of another width, or another vocabulary, is another prior
    with pytest.raises(g.ConceptPriorError, match="another text encoder"):
        g.check_concept(back, text_encoder=real.text_encoder)
    with pytest.raises(g.ConceptPriorError, match="another CLIP"):
        g.check_concept(back, clip=real.clip)
    assert g.text_encoder_identity(t5.replace(tokenizer=real.text_encoder.tokenizer)) != g.text_encoder_identity(t5)
    with pytest.raises(g.ConceptPriorError):
        g.encode_texts(real.text_encoder, ["a <elephant-ref>"], {"elephant-ref": back})
    with pytest.raises(g.ConceptPriorError, match="no CLIP image embedding"):
        g.check_concept(g.Concept("x", c.vectors, c.text_encoder), clip=tiny.clip)


def test_reference_images_are_composited_onto_white_and_padded_to_a_square(tmp_path):
    rgba = np.zeros((20, 40, 4), np.uint8)
    rgba[:, :20] = (255, 0, 0, 255)  # an opaque red left half, a transparent (black) right half
    Image.fromarray(rgba, "RGBA").save(tmp_path / "a.png")
    Image.fromarray(np.full((8, 8, 3), 10, np.uint8)).save(tmp_path / "b.jpg", quality=95)
    out = g.load_reference_images([tmp_path / "a.png", tmp_path / "b.jpg"], resolution=8)
    assert out.shape == (2, 8, 8, 3) and out.dtype == np.float32
    np.testing.assert_allclose(out[0, 0], 1.0, atol=1e-6)  # the padding above the 40x20 image: white
    np.testing.assert_allclose(out[0, 4, 6], 1.0, atol=0.02)  # transparent: white, not black
    np.testing.assert_allclose(out[0, 4, 1], [1.0, 0.0, 0.0], atol=0.05)
    np.testing.assert_allclose(out[1], 10 / 255, atol=0.02)


@pytest.fixture(scope="module")
def concept_file(files, snapshots):  # noqa: F811
    """``python -m posealign_jax.invert`` with a real --model and --clip (the random snapshots): 2 steps on the PNGs."""
    out = files["root"] / "ref.safetensors"
    argv = [a for p in files["images"] for a in ("--image", str(p))]
    assert invert.main([*argv, "--name", "ref", "--out", str(out), "--model", str(snapshots[0]), "--clip", str(snapshots[1]),
                        "--steps", "2", "--batch-size", str(CONFIG.batch_size), "--lr", str(CONFIG.learning_rate),
                        "--template", CONFIG.templates[0], "--init-word", "pig", "--quiet"]) == 0
    return out


def test_the_invert_cli_writes_a_concept_of_its_prior(files, real, concept_file):
    c = g.load_concept(concept_file)
    t5 = real.text_encoder
    assert c.name == "ref" and c.vectors.shape == (1, t5.config.d_model) and np.abs(c.vectors - g.init_vector(t5, "pig")).max() > 0
    assert g.check_concept(c, text_encoder=t5, clip=real.clip) is c
    assert c.info["steps"] == 2 and c.info["init_word"] == "pig" and len(c.info["images"]) == N_REFS
    assert np.isfinite(c.info["loss_first"]) and np.isfinite(c.info["loss_last"])
    assert c.info["command"][:3] == ["python", "-m", "posealign_jax.invert"]
    clip_refs = g.load_reference_images(files["images"], resolution=int(real.clip.config.vision.image_size))
    np.testing.assert_allclose(c.clip_image, np.asarray(g.clip_image_features(real.clip, jnp.asarray(clip_refs))).mean(0), atol=1e-5)


def test_a_concept_of_random_snapshots_matches_transformers_inputs_embeds_and_enters_both_stages(real, snapshots, concept_file):  # noqa: F811
    """The real IF path: the states with the learned vector equal transformers' T5EncoderModel called with the same
    ``inputs_embeds``; embed_prompts puts it in Stage II's states and Stage I's CLIP target, for a plain prompt and in a
    blend, beside a word prompt."""
    import torch
    import transformers

    t5 = real.text_encoder
    c = g.load_concept(concept_file)
    texts = ["a <ref>", "a pig"]
    tokens = g.concept_tokens(t5.tokenizer, texts, {"ref": c})
    ours = g.encode_texts(t5, texts, {"ref": c})
    embeds = np.array(g.concept_embeds(t5, jnp.asarray(tokens.ids), jnp.asarray(tokens.slots), jnp.asarray(c.vectors)))
    model = transformers.T5EncoderModel.from_pretrained(snapshots[0] / "text_encoder").eval()
    with torch.no_grad():
        theirs = model(inputs_embeds=torch.from_numpy(embeds), attention_mask=torch.from_numpy(tokens.mask.astype(np.int64)))
        plain = model(input_ids=torch.from_numpy(tokens.ids[1:].astype(np.int64)),
                      attention_mask=torch.from_numpy(tokens.mask[1:].astype(np.int64)))
    np.testing.assert_allclose(ours, theirs.last_hidden_state.numpy(), atol=2e-5)
    np.testing.assert_allclose(ours[1], plain.last_hidden_state.numpy()[0], atol=2e-5)  # no placeholder: the ids' own
    config = pl.RunConfig(stage1=pl.Stage1Config(steps=1, views=1), stage2=pl.Stage2Config(steps=1, views=1))
    emb = pl.embed_prompts(real, ["a <ref>", "a pig", "0.25 a <ref> + 0.75 a pig"], config=config, concepts={"ref": c})
    np.testing.assert_allclose(emb.cond[0, 0], g.encode_texts(t5, ["a <ref>" + config.prompt_suffix], {"ref": c})[0], atol=1e-5)
    np.testing.assert_allclose(emb.cond[2, 0], emb.cond[0, 0], atol=1e-5)
    np.testing.assert_allclose(emb.cond[1, 0], emb.cond[2, 1], atol=1e-5)
    np.testing.assert_allclose(emb.clip_text[0, 0], c.clip_target, atol=1e-6)
    np.testing.assert_allclose(emb.clip_text[1, 0], np.asarray(g.clip_text_features(real.clip, ["a pig"]))[0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(emb.weights[2]), [0.25, 0.75], atol=1e-6)
    score = metrics.prompt_text_embeddings(real.clip, ["a <ref>", "0.25 a <ref> + 0.75 a pig"], concepts={"ref": c})
    np.testing.assert_allclose(score, pl.blended_clip_text(emb)[[0, 2]], atol=1e-5)
    with pytest.raises(g.ConceptError, match="no concept of that name"):
        pl.embed_prompts(real, ["a <other>"], config=config, concepts={"ref": c})


def _run_args(files, out, *extra):
    return ["--mesh", str(files["mesh"]), "--out", str(out), "--model", str(files["bundle"]), "--stage1-steps", "0",
            "--stage2-steps", "0", "--picture-size", "32", "--turntable-frames", "2", "--score-views", "2",
            "--evaluator-views", "2", "--quiet", *extra]


def test_the_tiny_bundles_checked_t5_reads_a_concept_prompt(tiny, tiny_concept):
    """The tiny priors wrap their T5 in the species check: a concept prompt goes to the T5 itself, the others through
    the check; Stage I's target is the concept's image embedding."""
    c = g.load_concept(tiny_concept)
    bundle = pl.Priors.from_tiny(tiny)
    config = pl.RunConfig(stage1=pl.Stage1Config(steps=1, views=1), stage2=pl.Stage2Config(steps=1, views=1))
    emb = pl.embed_prompts(bundle, ["a <elephant-ref>", "a pig"], config=config, concepts={"elephant-ref": c})
    want = g.encode_texts(tiny.text_encoder, ["a <elephant-ref>" + config.prompt_suffix], {"elephant-ref": c})[0]
    np.testing.assert_allclose(emb.cond[0], want, atol=1e-5)
    np.testing.assert_allclose(emb.clip_text[0], c.clip_target, atol=1e-6)
    with pytest.raises(ValueError, match="names no species"):  # the check still guards the word prompts
        pl.embed_prompts(bundle, ["a <elephant-ref>", "a zebra"], config=config, concepts={"elephant-ref": c})


@pytest.mark.slow
def test_run_with_a_concept_in_one_vmap_with_word_prompts_records_the_concept_file(files, tiny_concept):
    """The tiny bundle (its T5 wrapped by the species check): "a <elephant-ref>" beside "an elephant", zero steps. The concept's image embedding is CLIP's text embedding of "an elephant" (``tiny_concept``), so its CLIP
    score is that prompt's; its file's sha256 is in config.json and in its prompt's metrics.json."""
    from posealign_jax._io import sha256

    out = files["root"] / "run"
    prompts = ["a <elephant-ref>", "an elephant"]
    assert main(_run_args(files, out, *[a for p in prompts for a in ("--prompt", p)], "--concept",
                          f"elephant-ref={tiny_concept}")) == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["settings"]["concepts"]["elephant-ref"]["sha256"] == sha256(tiny_concept)
    m, word = (json.loads((out / pl.slugify(p) / "metrics.json").read_text()) for p in prompts)
    assert m["concepts"] == {"elephant-ref": sha256(tiny_concept)} and "concepts" not in word
    assert m["species"] == "elephant" and 0 <= m["species_accuracy"] <= 1
    assert m["clip_score"] == pytest.approx(word["clip_score"], abs=1e-5)
    # evaluate --run scores with the run's concept file, checked against its recorded sha256
    from posealign_jax import evaluate

    doc = files["root"] / "run_evaluation.json"
    assert evaluate.main(["--run", str(out), "--views", "2", "--evaluator-views", "0", "--json", str(doc)]) == 0
    scored = {r["prompt"]: r["clip_score"] for r in json.loads(doc.read_text())["results"]}
    assert scored["a <elephant-ref>"] == pytest.approx(m["clip_score"], abs=1e-4)


def test_bad_invert_input_is_one_line_and_exit_2(files, snapshots, tmp_path, capsys):  # noqa: F811
    (tmp_path / "text.png").write_text("not an image")
    (tmp_path / "empty.png").write_bytes(b"")
    Image.new("RGBA", (8, 8), (0, 0, 0, 0)).save(tmp_path / "clear.png")  # transparent everywhere: white, nothing on it
    good = str(files["images"][0])
    base = ["--name", "x", "--model", str(files["bundle"]), "--steps", "1", "--quiet"]
    (tmp_path / "taken.safetensors").write_bytes(b"")
    cases = {
        "missing image": ([*base, "--image", str(tmp_path / "nope.png")], "no such image file"),
        "not an image": ([*base, "--image", str(tmp_path / "text.png")], "not an image"),
        "zero-size image": ([*base, "--image", str(tmp_path / "empty.png")], "empty"),
        "blank image": ([*base, "--image", str(tmp_path / "clear.png")], "is blank"),
        "bad name": (["--image", good, "--name", "a b", "--model", str(files["bundle"])], "concept name"),
        "existing out": ([*base, "--image", good, "--out", str(tmp_path / "taken.safetensors")], "already exists"),
        "bad model": ([*base, "--image", good, "--model", str(tmp_path)], "--model"),
        "zero learning rate": ([*base, "--image", good, "--lr", "0"], "--lr 0.0: give a positive number"),
        "negative steps": ([*base, "--image", good, "--steps", "-1"], "--steps -1: give an integer of at least 0"),
        "no vectors": ([*base, "--image", good, "--vectors", "0"], "--vectors 0: give an integer of at least 1"),
        "a folder as the image": ([*base, "--image", str(tmp_path)], "is a folder, not an image file"),
        "a folder as the out": ([*base, "--image", good, "--out", str(tmp_path), "--overwrite"], "is a folder: give a file name"),
        "seed out of range": ([*base, "--image", good, "--seed", str(-2**63 - 1)], "--seed: -9223372036854775809 is out of range"),
        "no image": ([*base], "--image"),
        "template without a placeholder": ([*base, "--image", good, "--template", "a pig"], "exactly one '{}'"),
        "template longer than the T5 reads": (["--image", good, "--name", "x", "--model", str(snapshots[0]), "--clip",
                                               str(snapshots[1])], "does not fit"),
    }
    for case, (argv, expected) in cases.items():
        if "--out" not in argv:
            argv = [*argv, "--out", str(tmp_path / "c.safetensors")]
        assert invert.main(argv) == 2, case
        err = capsys.readouterr().err
        assert "Traceback" not in err, (case, err)
        lines = [line for line in err.splitlines() if line.startswith("invert: error:")]
        assert len(lines) == 1 and expected in lines[0], (case, err)
        assert not (tmp_path / "c.safetensors").exists()


def test_bad_concept_input_to_run_is_one_line_and_exit_2(files, tiny, tiny_concept, tmp_path, capsys):
    from safetensors.numpy import save_file

    (tmp_path / "junk.safetensors").write_bytes(b"\x00" * 40)
    save_file({"vectors": np.ones((1, 4), np.float32)}, str(tmp_path / "plain.safetensors"))
    other = g.save_concept(tmp_path / "other.safetensors", g.Concept("elephant-ref", np.ones((1, 5), np.float32), "0" * 64))
    use = ["--prompt", "a <elephant-ref>"]
    cases = {
        "prompt without its concept": ([*use], "no --concept elephant-ref=FILE"),
        "malformed --concept": ([*use, "--concept", "elephant-ref"], "NAME=FILE"),
        "bad concept name": (["--prompt", "a pig", "--concept", "a b=x.safetensors"], "concept name"),
        "malformed placeholder": (["--prompt", "a <>"], "not a concept name"),
        "missing concept file": ([*use, "--concept", f"elephant-ref={tmp_path / 'nope.safetensors'}"], "no such concept file"),
        "not a safetensors file": ([*use, "--concept", f"elephant-ref={tmp_path / 'junk.safetensors'}"], "not a safetensors file"),
        "not a concept file": ([*use, "--concept", f"elephant-ref={tmp_path / 'plain.safetensors'}"], "not a concept file"),
        "concept of another prior": ([*use, "--concept", f"elephant-ref={other}"], "another text encoder"),
        "concept given twice": ([*use, "--concept", f"elephant-ref={tiny_concept}", "--concept", f"elephant-ref={other}"],
                                "given twice"),
    }
    for case, (argv, expected) in cases.items():
        out = tmp_path / "out"
        assert main(_run_args(files, out, *argv)) == 2, case
        line = one_error_line(capsys.readouterr().err)
        assert expected in line, (case, line)
        assert not out.exists(), case


@pytest.mark.slow
def test_both_stages_with_a_concept_and_a_blend_of_it(files, tiny_concept):
    """1 + 1 steps with "a <elephant-ref>", a blend of it with "a pig", and "a pig", in one vmap."""
    out = files["root"] / "run_full"
    prompts = ["a <elephant-ref>", "0.5 a <elephant-ref> + 0.5 a pig", "a pig"]
    argv = _run_args(files, out, *[a for p in prompts for a in ("--prompt", p)], "--concept", f"elephant-ref={tiny_concept}")
    argv[argv.index("--stage1-steps") + 1] = argv[argv.index("--stage2-steps") + 1] = "1"
    assert main(argv) == 0
    for p in prompts:
        m = json.loads((out / pl.slugify(p) / "metrics.json").read_text())
        assert m["steps_run"] == {"stage1": 1, "stage2": 1} and not m["failed"], p
