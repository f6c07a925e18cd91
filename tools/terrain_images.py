"""python tools/terrain_images.py OUT N [SEED]: N hill-shaded fractal terrains with craters (512^2), written as unpaired images of a
pair dataset (experiment: real-looking texture for distillation)."""
import math, sys
import numpy as np, cv2
from astrofeat.data.homography_pairs import value_noise, write_homography_pairs

def fractal_height(rng, n, a):
    fy = np.fft.fftfreq(n)[:, None]; fx = np.fft.rfftfreq(n)[None, :]
    f = np.sqrt(fx ** 2 + fy ** 2); f[0, 0] = 1
    spec = (rng.normal(size=f.shape) + 1j * rng.normal(size=f.shape)) * f ** (-a)
    spec[0, 0] = 0
    h = np.fft.irfft2(spec, s=(n, n))
    return (h / h.std()).astype(np.float32)

def add_craters(rng, h, count):
    n = h.shape[0]
    yy, xx = np.mgrid[0:n, 0:n]
    for _ in range(count):
        r = math.exp(rng.uniform(math.log(2.5), math.log(60)))
        cx, cy = rng.uniform(0, n, 2); fresh = rng.uniform(0.25, 1.0)
        R = int(3 * r) + 2
        x0, x1, y0, y1 = max(0, int(cx) - R), min(n, int(cx) + R), max(0, int(cy) - R), min(n, int(cy) + R)
        if x0 >= x1 or y0 >= y1: continue
        rho = np.hypot(xx[y0:y1, x0:x1] - cx, yy[y0:y1, x0:x1] - cy) / r
        d, rim = 0.22 * r * fresh, 0.05 * r * fresh
        z = np.where(rho <= 1, d * (rho ** 2 - 1) + rim, rim * np.clip(rho, 1, None) ** -3)
        h[y0:y1, x0:x1] += z.astype(np.float32)
    return h

def shade(h, elev, az, albedo):
    n = h.shape[0]
    gy, gx = np.gradient(h)
    s = np.array([math.cos(elev) * math.cos(az), math.cos(elev) * math.sin(az), math.sin(elev)])
    norm = np.sqrt(gx ** 2 + gy ** 2 + 1)
    lam = np.clip((-gx * s[0] - gy * s[1] + s[2]) / norm, 0, None)
    # cast shadows: rotate so the Sun shines along +x, sweep, rotate back
    c = (n / 2, n / 2)
    M = cv2.getRotationMatrix2D(c, math.degrees(az), 1.0)
    big = int(n * 1.5); M[:, 2] += (big - n) / 2
    hr = cv2.warpAffine(h, M, (big, big), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    t = math.tan(elev)
    x = np.arange(big, dtype=np.float32)[None, :]
    runmax = np.maximum.accumulate(hr + x * t, axis=1)
    shadow_r = ((hr + x * t) < runmax - 1e-3).astype(np.float32)
    Mi = cv2.invertAffineTransform(M)
    shadow = cv2.warpAffine(shadow_r, Mi, (n, n), flags=cv2.INTER_LINEAR) > 0.5
    img = albedo * lam * (~shadow)
    return img.astype(np.float32)

def terrain(rng, n=512):
    h = fractal_height(rng, n, rng.uniform(1.5, 2.1))
    gy, gx = np.gradient(h)
    h = h * (rng.uniform(0.08, 0.35) / math.sqrt(float((gx ** 2 + gy ** 2).mean())))  # RMS slope
    h = add_craters(rng, h, int(rng.integers(10, 300)))
    albedo = 1 + rng.uniform(0.05, 0.3) * (value_noise(rng, n, n, (8, 16, 32, 64)) - 0.5) * 2
    img = shade(h, math.radians(rng.uniform(12, 65)), rng.uniform(0, 2 * math.pi), albedo)
    img = img / max(np.percentile(img, 99.5), 1e-6) * rng.uniform(0.55, 1.0)
    img = img + rng.normal(0, rng.uniform(0.002, 0.01), img.shape)
    return np.clip(img, 0, 1).astype(np.float32)

if __name__ == "__main__":
    out, count = sys.argv[1], int(sys.argv[2]); seed = int(sys.argv[3]) if len(sys.argv) > 3 else 0
    rng = np.random.default_rng(seed)
    imgs = [terrain(rng) for _ in range(count)]
    write_homography_pairs(out, [], seed=seed, unpaired=imgs, name="terrain")
    print(out, count)
