#!/usr/bin/env python3
"""Reference PSNR and SSIM from scikit-image, for tests/skimage_agreement.rs.

Usage: skimage_metrics.py WIDTH HEIGHT GT.rgb TEST.rgb [WIDTH HEIGHT GT.rgb TEST.rgb ...]

Each *.rgb file is raw row-major interleaved RGB8, WIDTH x HEIGHT pixels.
For each pair prints one line "PSNR SSIM" (repr of the float64 values,
"inf" for identical images), computed on the images scaled to [0, 1] with

  peak_signal_noise_ratio(gt, test, data_range=1)
  structural_similarity(gt, test, data_range=1, channel_axis=-1,
                        gaussian_weights=True, sigma=1.5,
                        use_sample_covariance=False)

Exits with status 3 and a message when numpy or scikit-image is missing.
"""
import sys
import warnings

try:
    import numpy as np
    import skimage
    from skimage.metrics import peak_signal_noise_ratio, structural_similarity
except ImportError as e:
    sys.stderr.write(f"cannot import scikit-image ({e}): pip install scikit-image==0.26.0\n")
    sys.exit(3)


def load(path, width, height):
    data = np.fromfile(path, dtype=np.uint8)
    if data.size != width * height * 3:
        sys.exit(f"{path}: {data.size} bytes, expected {width * height * 3}")
    return data.reshape(height, width, 3).astype(np.float64) / 255.0


def main(argv):
    if len(argv) == 0 or len(argv) % 4 != 0:
        sys.exit(__doc__)
    sys.stderr.write(f"scikit-image {skimage.__version__}\n")
    for i in range(0, len(argv), 4):
        width, height = int(argv[i]), int(argv[i + 1])
        gt = load(argv[i + 2], width, height)
        test = load(argv[i + 3], width, height)
        with warnings.catch_warnings():
            # Identical images: division by zero gives inf, as intended.
            warnings.simplefilter("ignore", RuntimeWarning)
            psnr = peak_signal_noise_ratio(gt, test, data_range=1)
        ssim = structural_similarity(
            gt,
            test,
            data_range=1,
            channel_axis=-1,
            gaussian_weights=True,
            sigma=1.5,
            use_sample_covariance=False,
        )
        print(f"{float(psnr)!r} {float(ssim)!r}")


if __name__ == "__main__":
    main(sys.argv[1:])
