"""Regenerates the fixtures of `pillow_fixtures_bit_exact` (tests/preprocess.rs) with Pillow.

Run from this folder: python make.py ../../../../tests/data/images/building/3.jpg
It writes the images and prints the test's table: upstream's `load_and_preprocess_images`
sizing (crop / pad, multiples of 14, Python rounding), Pillow's BICUBIC resize, white padding,
and an FNV-1a hash of each resulting 8-bit HWC frame.
"""
import os
import sys

from PIL import Image


def fnv(b):
    h = 0xCBF29CE484222325
    for x in b:
        h = ((h ^ x) * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return h


def prep(im, target, mode):
    if im.mode == "RGBA":
        im = Image.alpha_composite(Image.new("RGBA", im.size, (255, 255, 255, 255)), im)
    im = im.convert("RGB")
    w, h = im.size
    if mode == "pad" and w < h:
        nh, nw = target, round(w * (target / h) / 14) * 14
    else:
        nw, nh = target, round(h * (target / w) / 14) * 14
    im = im.resize((nw, nh), Image.Resampling.BICUBIC)
    if mode == "crop" and nh > target:
        s = (nh - target) // 2
        im = im.crop((0, s, nw, s + target))
    if mode == "pad":
        c = Image.new("RGB", (target, target), (255, 255, 255))
        c.paste(im, ((target - nw) // 2, (target - im.size[1]) // 2))
        im = c
    return im


src = Image.open(sys.argv[1]).convert("RGB").resize((160, 120), Image.Resampling.LANCZOS)
src.convert("L").save("gray.jpg", quality=85)
src.save("s444.jpg", quality=90, subsampling=0)
src.save("s422.jpg", quality=80, subsampling=1)
src.save("s420_progressive.jpg", quality=75, progressive=True)
src.crop((0, 0, 101, 67)).save("odd_size.jpg", quality=70)
rgba = src.convert("RGBA")
rgba.putalpha(Image.linear_gradient("L").resize(src.size))
rgba.save("rgba.png")
src.convert("P", palette=Image.Palette.ADAPTIVE, colors=64).save("palette.png")
src.crop((0, 0, 90, 120)).save("portrait.png")
for n in sorted(f for f in os.listdir(".") if f.endswith((".jpg", ".png"))):
    for t in (518, 84):
        for m in ("crop", "pad"):
            im = prep(Image.open(n), t, m)
            print(f'        ("{n}", {t}, Mode::{m.capitalize()}, {im.size[1]}, {im.size[0]}, 0x{fnv(im.tobytes()):016x}),')
