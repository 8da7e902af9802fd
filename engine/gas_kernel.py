"""The compiled core of the 0D gas-exchange model: right-hand side and RK4 driver (numba).

Pure numerics over flat arrays; :mod:`engine.gas` builds the arrays, calls :func:`integrate` and
reads the results. The equations are docs/model.md section 19; each line cites its source.

All kernels live in this one module: numba keys its on-disk cache on the source file of each
function, so a kernel calling a changed kernel of another file would load stale code.
``cache=True`` so that a new process loads the machine code (0.4 s measured) instead of compiling
it (4 s); no ``fastmath``, so results are reproducible bit for bit.

Angles are crank degrees of the cycle window (cylinder-local, 180 to 900: BDC after expansion to
the next one); derivatives are per crank degree; flows are kg/s, positive into the cylinder.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from camless.runtime import kernels
from camless.runtime.kernels import borrow, keep

# borrow's code is compiled into integrate, and numba keys this file's cache on this file alone: a change to
# camless/runtime/kernels.py bumps its VERSION, and this line with it
BORROW_VERSION = 1
assert kernels.VERSION == BORROW_VERSION, "camless.runtime.kernels changed: bump BORROW_VERSION here (a fresh cache)"

jit = njit(cache=True, nogil=True, error_model="numpy")

# --- the state vector --------------------------------------------------------------------------
S_M = 0  # cylinder mass, kg
S_T = 1  # cylinder temperature, K
S_MB = 2  # burned (non-fresh) mass in the cylinder, kg
S_PI_Y, S_PI_H = 3, 4  # intake port gas next to the valves: burned fraction, specific enthalpy J/kg
S_PE_Y, S_PE_H = 5, 6  # exhaust port gas next to the valves: burned fraction, specific enthalpy J/kg
N_DYN = 7  # the states above carry over from cycle to cycle; the ones below are this cycle's integrals
S_W = 7  # work on the piston, int p dV, J
S_QW = 8  # heat to the walls, J
S_QC = 9  # heat released by combustion, J
S_MI_FWD, S_MI_BACK = 10, 11  # mass in through the intake valves, mass pushed back into the intake port, kg
S_ME_FWD, S_ME_BACK = 12, 13  # mass out through the exhaust valves, mass back from the exhaust port, kg
S_AIR_NET = 14  # fresh (unburned) mass, net, through the intake valves, kg
S_H_IN = 15  # enthalpy in, net, through the valves and with the fuel, J
S_MF = 16  # fuel mass added by the burn, kg
S_H_EXH = 17  # enthalpy carried out through the exhaust valves, J
N_STATE = 18

# --- the parameter vector ----------------------------------------------------------------------
C_R, C_CVA, C_CVB = 0, 1, 2  # R; cv = C_CVA + C_CVB T (C_CVA is cv extrapolated to 0 K)
C_BORE, C_RC, C_ROD, C_AP, C_VC, C_DECK = 3, 4, 5, 6, 7, 8
C_OMEGA = 9  # rad/s
C_PI, C_TI, C_PE, C_TE = 10, 11, 12, 13  # manifolds
C_TW = 14
C_WOSCHNI, C_WK, C_C1GE, C_C1CL, C_C2, C_SP, C_VD = 15, 16, 17, 18, 19, 20, 21
C_SOC, C_DUR, C_WA, C_WM, C_COMB, C_AFR, C_ETA, C_LHV, C_TF = 22, 23, 24, 25, 26, 27, 28, 29, 30
C_EPS = 31  # linear-flow band, fraction of the upstream pressure
C_LIFT0, C_DLIFT = 32, 33  # lift grid: first angle, spacing (deg)
C_DLD = 34  # Cd table spacing in L/D
C_STAB, C_MAXSUB = 35, 36
C_AREA_F = 37
C_VPORT_I, C_VPORT_E = 38, 39  # volumes of the well-mixed port gas next to the valves, m^3
N_PAR = 40

# --- values set at the start of combustion -----------------------------------------------------
A_MF, A_MU0, A_PR, A_VR, A_TR, A_KR, A_BURN, A_GE = 0, 1, 2, 3, 4, 5, 6, 7
N_AUX = 8  # A_GE: 1 in a segment where a valve is open (Woschni's gas-exchange phase)

# --- the per-point diagnostics -----------------------------------------------------------------
D_P, D_V, D_MI, D_ME, D_AI, D_AE = 0, 1, 2, 3, 4, 5
N_DIAG = 6

DEG = math.pi / 180.0


@jit
def h_of_T(T, a, b, R):
    """Specific enthalpy from 0 K of the linear-cv gas, J/kg: h = u + R T, u = a T + b T^2 / 2."""
    return (a + R) * T + 0.5 * b * T * T


@jit
def T_of_h(h, a, b, R):
    """The inverse of :func:`h_of_T` (the positive root of the quadratic)."""
    ap = a + R
    if b <= 0.0:
        return h / ap
    return (-ap + math.sqrt(ap * ap + 2.0 * b * h)) / b


@jit
def k_of_T(T, a, b, R):
    cv = a + b * T
    return (cv + R) / cv


@jit
def flow_function(pr, k):
    """psi(p_T/p_0) with mdot = Cd A p_0 / sqrt(R T_0) psi: isentropic orifice flow, choked below the critical ratio."""
    crit = (2.0 / (k + 1.0)) ** (k / (k - 1.0))
    if pr <= crit:
        return math.sqrt(k) * (2.0 / (k + 1.0)) ** ((k + 1.0) / (2.0 * (k - 1.0)))  # Heywood eq. (C.9)
    return pr ** (1.0 / k) * math.sqrt(2.0 * k / (k - 1.0) * (1.0 - pr ** ((k - 1.0) / k)))  # Heywood eq. (C.8)


@jit
def orifice_mdot(A_eff, p0, T0, pT, k, R, eps):
    """Mass flow from the upstream stagnation state (p0, T0) to the downstream pressure pT, kg/s (>= 0).

    A_eff = Cd x reference area. Within ``eps`` of pressure equality the flow is linear in the
    difference, matched to Eq. (C.8) at p_T/p_0 = 1 - eps: (C.8) has an infinite slope at zero
    difference, which no explicit integrator could follow.
    """
    if A_eff <= 0.0 or pT >= p0:
        return 0.0
    pr = pT / p0
    scale = A_eff * p0 / math.sqrt(R * T0)
    lin = 1.0 - eps
    if pr > lin:
        return scale * flow_function(lin, k) * (1.0 - pr) / eps
    return scale * flow_function(pr, k)


@jit
def volume(theta, c):
    """(V, dV/dtheta per deg, x): exact slider-crank, V = V_c + A_p x (Heywood eqs. (2.4)-(2.6))."""
    th = theta * DEG
    r = c[C_RC]
    l = c[C_ROD]
    s = math.sin(th)
    co = math.cos(th)
    root = math.sqrt(l * l - r * r * s * s)
    x = r + l - (r * co + root)
    dx = r * s * (1.0 + r * co / root) * DEG
    return c[C_VC] + c[C_AP] * x, c[C_AP] * dx, x


@jit
def lift_at(lift, j, theta, th0, dth):
    """Valve j's lift at theta, m: linear on the uniform grid, 0 outside it, never negative."""
    n = lift.shape[1]
    q = (theta - th0) / dth
    if q <= 0.0:
        v = lift[j, 0]
    elif q >= n - 1:
        v = lift[j, n - 1]
    else:
        i = int(q)
        f = q - i
        v = lift[j, i] + f * (lift[j, i + 1] - lift[j, i])
    return v if v > 0.0 else 0.0


@jit
def cd_at(cd, kind, x, dld):
    """Curtain-area discharge coefficient of valve kind (0 intake, 1 exhaust) at L/D = x; the last value beyond the table."""
    n = cd.shape[1]
    q = x / dld
    if q >= n - 1:
        return cd[kind, n - 1]
    i = int(q)
    f = q - i
    return cd[kind, i] + f * (cd[kind, i + 1] - cd[kind, i])


@jit
def effective_areas(theta, c, lift, kinds, diam, cd):
    """(intake, exhaust) Cd x curtain area pi D_v L summed over the valves of each kind, m^2."""
    ai = 0.0
    ae = 0.0
    for j in range(kinds.shape[0]):
        L = lift_at(lift, j, theta, c[C_LIFT0], c[C_DLIFT])
        if L > 0.0:
            d = diam[j]
            A = math.pi * d * L * cd_at(cd, kinds[j], L / d, c[C_DLD])  # curtain area x Cd(L/D_v)
            if kinds[j] == 0:
                ai += A
            else:
                ae += A
    return ai, ae


@jit
def port_mass(p, h, V, a, b, R):
    """Mass of a port's well-mixed gas of specific enthalpy h at pressure p in volume V, kg."""
    return p * V / (R * T_of_h(h, a, b, R))


@jit
def rhs(theta, y, c, aux, lift, kinds, diam, cd, dy, diag):
    """dy/dtheta (per crank degree) of the single-zone open system, and the point's diagnostics."""
    R = c[C_R]
    a = c[C_CVA]
    b = c[C_CVB]
    m = y[S_M]
    T = y[S_T]
    yb = y[S_MB] / m
    if yb < 0.0:
        yb = 0.0
    elif yb > 1.0:
        yb = 1.0
    V, dV, x = volume(theta, c)
    p = m * R * T / V  # ideal gas
    cv = a + b * T
    u = a * T + 0.5 * b * T * T
    h = u + R * T
    f = DEG / c[C_OMEGA]  # s per crank degree
    eps = c[C_EPS]
    ai, ae = effective_areas(theta, c, lift, kinds, diam, cd)
    p_in = c[C_PI]
    p_ex = c[C_PE]

    # Intake valves: in from the port's gas, or out into it (pressure decides the direction).
    mi = 0.0
    hi = 0.0
    ybi = 0.0
    if ai > 0.0:
        if p_in > p:
            hi = y[S_PI_H]
            ybi = y[S_PI_Y]
            T0 = T_of_h(hi, a, b, R)
            mi = orifice_mdot(ai, p_in, T0, p, k_of_T(T0, a, b, R), R, eps)
        else:
            mi = -orifice_mdot(ai, p, T, p_in, k_of_T(T, a, b, R), R, eps)
            hi = h
            ybi = yb

    # Exhaust valves: out into the port, or back from the port's gas.
    me = 0.0
    he = 0.0
    ybe = 0.0
    if ae > 0.0:
        if p >= p_ex:
            me = -orifice_mdot(ae, p, T, p_ex, k_of_T(T, a, b, R), R, eps)
            he = h
            ybe = yb
        else:
            he = y[S_PE_H]
            ybe = y[S_PE_Y]
            T0 = T_of_h(he, a, b, R)
            me = orifice_mdot(ae, p_ex, T0, p, k_of_T(T0, a, b, R), R, eps)

    # Combustion: a Wiebe burn of the fuel fixed at its start.
    dmf = 0.0
    dqc = 0.0
    dmb_c = 0.0
    burning = aux[A_BURN] > 0.0 and aux[A_MF] > 0.0
    if burning:
        z = (theta - c[C_SOC]) / c[C_DUR]
        if z > 0.0:
            wa = c[C_WA]
            wm = c[C_WM]
            zm = z**wm
            dxb = wa * (wm + 1.0) / c[C_DUR] * zm * math.exp(-wa * zm * z)  # d/dtheta of Heywood eq. (9.23)
            dmf = aux[A_MF] * dxb
            dqc = c[C_ETA] * c[C_LHV] * dmf  # eta_c m_f Q_LHV dx_b
            dmb_c = (aux[A_MU0] + aux[A_MF]) * dxb  # air and fuel become burned gas together

    # Wall heat transfer: Woschni (Heywood sec. 12.4.3, eqs. (12.19), (12.20)); the phase is the segment's.
    dqw = 0.0
    if c[C_WOSCHNI] > 0.0:
        sp = c[C_SP]
        if aux[A_GE] > 0.0:
            w = c[C_C1GE] * sp  # gas exchange: C1 = 6.18, C2 = 0
        else:
            w = c[C_C1CL] * sp  # compression, combustion, expansion: C1 = 2.28
            if burning:
                p_mot = aux[A_PR] * (aux[A_VR] / V) ** aux[A_KR]  # motored pressure, polytropic from the start of combustion
                dp = p - p_mot
                if dp > 0.0:
                    w += c[C_C2] * c[C_VD] * aux[A_TR] / (aux[A_PR] * aux[A_VR]) * dp  # C2 Vd T_r/(p_r V_r) (p - p_m)
        hc = c[C_WK] * c[C_BORE] ** -0.2 * (p * 1e-3) ** 0.8 * T**-0.55 * w**0.8  # W/(m^2 K), p in kPa
        area = c[C_AREA_F] * (2.0 * c[C_AP] + math.pi * c[C_BORE] * (c[C_DECK] + x))  # head + crown + exposed liner
        dqw = hc * area * (T - c[C_TW]) * f

    hf = h_of_T(c[C_TF], a, b, R)
    fmi = mi * f
    fme = me * f
    dy[S_M] = fmi + fme + dmf
    dy[S_MB] = fmi * ybi + fme * ybe + dmb_c
    # First law of the open system, m cv dT = dQ_c - dQ_w - p dV + sum (h_k - u) dm_k (Heywood eq. (10.1), with u(T))
    dy[S_T] = (dqc - dqw - p * dV + (hi - u) * fmi + (he - u) * fme + (hf - u) * dmf) / (m * cv)

    # The ports' gas next to the valves, well mixed at the manifold's pressure: what enters it mixes in,
    # as much goes on (into the manifold, or into the cylinder while the manifold refills the port).
    if fmi != 0.0:
        mp = port_mass(p_in, y[S_PI_H], c[C_VPORT_I], a, b, R)
        if fmi > 0.0:  # drawn into the cylinder, refilled with fresh manifold gas
            dy[S_PI_Y] = fmi * (0.0 - y[S_PI_Y]) / mp
            dy[S_PI_H] = fmi * (h_of_T(c[C_TI], a, b, R) - y[S_PI_H]) / mp
        else:  # cylinder gas pushed back into the port
            dy[S_PI_Y] = -fmi * (yb - y[S_PI_Y]) / mp
            dy[S_PI_H] = -fmi * (h - y[S_PI_H]) / mp
    else:
        dy[S_PI_Y] = 0.0
        dy[S_PI_H] = 0.0
    if fme != 0.0:
        mp = port_mass(p_ex, y[S_PE_H], c[C_VPORT_E], a, b, R)
        if fme < 0.0:  # cylinder gas out into the port
            dy[S_PE_Y] = -fme * (yb - y[S_PE_Y]) / mp
            dy[S_PE_H] = -fme * (h - y[S_PE_H]) / mp
        else:  # drawn back into the cylinder, refilled from the exhaust manifold
            dy[S_PE_Y] = fme * (1.0 - y[S_PE_Y]) / mp
            dy[S_PE_H] = fme * (h_of_T(c[C_TE], a, b, R) - y[S_PE_H]) / mp
    else:
        dy[S_PE_Y] = 0.0
        dy[S_PE_H] = 0.0

    dy[S_W] = p * dV
    dy[S_QW] = dqw
    dy[S_QC] = dqc
    dy[S_MI_FWD] = fmi if fmi > 0.0 else 0.0
    dy[S_MI_BACK] = -fmi if fmi < 0.0 else 0.0
    dy[S_ME_FWD] = -fme if fme < 0.0 else 0.0
    dy[S_ME_BACK] = fme if fme > 0.0 else 0.0
    dy[S_AIR_NET] = fmi * (1.0 - ybi)
    dy[S_H_IN] = hi * fmi + he * fme + hf * dmf
    dy[S_MF] = dmf
    dy[S_H_EXH] = -fme * h if fme < 0.0 else 0.0
    diag[D_P] = p
    diag[D_V] = V
    diag[D_MI] = mi
    diag[D_ME] = me
    diag[D_AI] = ai
    diag[D_AE] = ae


@jit
def _kind_rate(area, T_hot, T_cold, p_hi, V, m_port, c):
    """Largest |lambda| per crank degree that one kind's open valves give the state.

    Cylinder pressure relaxing to the manifold's: the linear band's slope
    G = A psi(1 - eps) / (eps sqrt(R T_0)) (kg/(s Pa), the flow function's steepest) times
    dp/dm = k R T_0 / V (gas of T_0 entering or leaving at constant volume), A psi k sqrt(R T_0) / (eps V);
    and the port's gas mixing: choked flow over the port's mass.
    """
    if area <= 0.0:
        return 0.0
    R = c[C_R]
    k = k_of_T(300.0, c[C_CVA], c[C_CVB], R)  # the largest k of the gas: over-estimates
    eps = c[C_EPS]
    cyl = area * flow_function(1.0 - eps, k) * k * math.sqrt(R * T_hot) / (eps * V)
    port = area * p_hi / math.sqrt(R * T_cold) * flow_function(0.0, k) / m_port
    return max(cyl, port) * DEG / c[C_OMEGA]


@jit
def substeps(theta, hstep, y, c, lift, kinds, diam, cd):
    """RK4 sub-steps for a base step: enough that |lambda h| stays below C_STAB.

    The stiff modes are those of :func:`_kind_rate`, taken with the larger area, the smaller
    volume and the higher pressure of the step's two ends and, for the pressure mode, the hotter of
    the gases that can flow (for the port mode the colder): an over-estimate.
    """
    ai0, ae0 = effective_areas(theta, c, lift, kinds, diam, cd)
    ai1, ae1 = effective_areas(theta + hstep, c, lift, kinds, diam, cd)
    ai = max(ai0, ai1)
    ae = max(ae0, ae1)
    if ai <= 0.0 and ae <= 0.0:
        return 1
    R = c[C_R]
    a = c[C_CVA]
    b = c[C_CVB]
    T = y[S_T]
    t_pi = T_of_h(y[S_PI_H], a, b, R)
    t_pe = T_of_h(y[S_PE_H], a, b, R)
    v0, _, _ = volume(theta, c)
    v1, _, _ = volume(theta + hstep, c)
    vmin = min(v0, v1)
    p = y[S_M] * R * T / vmin
    mpi = c[C_PI] * c[C_VPORT_I] / (R * t_pi)
    mpe = c[C_PE] * c[C_VPORT_E] / (R * t_pe)
    lam = (_kind_rate(ai, max(T, t_pi), min(T, t_pi), max(p, c[C_PI]), vmin, mpi, c)
           + _kind_rate(ae, max(T, t_pe), min(T, t_pe), max(p, c[C_PE]), vmin, mpe, c))
    n = int(math.ceil(lam * abs(hstep) / c[C_STAB]))
    if n < 1:
        n = 1
    mx = int(c[C_MAXSUB])
    if n > mx:
        n = mx
    return n


@jit
def rk4_step(theta, y, h, c, aux, lift, kinds, diam, cd, k1, k2, k3, k4, tmp, diag, out):
    """One classical RK4 step of length h (deg) from (theta, y) into out; diag gets the start point's diagnostics."""
    n = y.shape[0]
    rhs(theta, y, c, aux, lift, kinds, diam, cd, k1, diag)
    for i in range(n):
        tmp[i] = y[i] + 0.5 * h * k1[i]
    rhs(theta + 0.5 * h, tmp, c, aux, lift, kinds, diam, cd, k2, diag[N_DIAG:])
    for i in range(n):
        tmp[i] = y[i] + 0.5 * h * k2[i]
    rhs(theta + 0.5 * h, tmp, c, aux, lift, kinds, diam, cd, k3, diag[N_DIAG:])
    for i in range(n):
        tmp[i] = y[i] + h * k3[i]
    rhs(theta + h, tmp, c, aux, lift, kinds, diam, cd, k4, diag[N_DIAG:])
    for i in range(n):
        out[i] = y[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])


@jit
def start_combustion(y, theta, c, aux):
    """At the start of combustion: the fuel from the fresh mass present (stoichiometric), and Woschni's reference state."""
    m = y[S_M]
    mu = m - y[S_MB]
    if mu < 0.0:
        mu = 0.0
    aux[A_MU0] = mu
    # no fuel for a charge with (next to) no fresh gas: a deactivated cylinder, whose burned gas keeps the
    # RK4 quadrature error of the last burn's Wiebe integral (some 1e-11 of it) as "fresh" mass
    aux[A_MF] = mu / c[C_AFR] if c[C_COMB] > 0.0 and mu > 1e-6 * m else 0.0
    V, _, _ = volume(theta, c)
    aux[A_PR] = m * c[C_R] * y[S_T] / V
    aux[A_VR] = V
    aux[A_TR] = y[S_T]
    aux[A_KR] = k_of_T(y[S_T], c[C_CVA], c[C_CVB], c[C_R])
    aux[A_BURN] = 1.0


@jit
def integrate(y, theta0, seg_end, seg_n, seg_ge, soc_seg, c, lift, kinds, diam, cd, tr_theta, tr_y, tr_diag, aux):
    """Integrate one cycle window from theta0 in segments: seg_n[s] equal base steps up to seg_end[s].

    ``seg_ge[s]`` is 1 where a valve is open in the segment (Woschni's gas-exchange phase, so no step
    straddles its switch). ``y`` is the start state and is overwritten with the end state. At the end
    of segment ``soc_seg`` (the start of combustion) the fuel is fixed. Every base step's end state goes
    into ``tr_y`` (row 0: the start) with its angle and diagnostics. Returns the RK4 sub-steps taken.
    """
    n = y.shape[0]
    # borrowed views (camless.runtime.kernels): rk4_step and rhs take a dozen arrays each, and numba's
    # reference counting of them at every call is work the loop need not do; the owners live to the end
    own = np.empty((7, n))
    diag_own = np.empty(2 * N_DIAG)
    w = borrow(own)
    k1, k2, k3, k4, tmp, ynew, dummy = w[0], w[1], w[2], w[3], w[4], w[5], w[6]
    diag = borrow(diag_own)
    y, seg_end, seg_n, seg_ge, c, lift, kinds = borrow(y), borrow(seg_end), borrow(seg_n), borrow(seg_ge), borrow(c), borrow(lift), borrow(kinds)
    diam, cd, tr_theta, tr_y, tr_diag, aux = borrow(diam), borrow(cd), borrow(tr_theta), borrow(tr_y), borrow(tr_diag), borrow(aux)
    for i in range(N_AUX):
        aux[i] = 0.0
    theta = theta0
    row = 0
    tr_theta[0] = theta
    for i in range(n):
        tr_y[0, i] = y[i]
    total = 0
    for s in range(seg_end.shape[0]):
        aux[A_GE] = float(seg_ge[s])
        ns = seg_n[s]
        t_start = theta
        hb = (seg_end[s] - t_start) / ns
        for k in range(ns):
            ta = t_start + k * hb
            tb = seg_end[s] if k == ns - 1 else t_start + (k + 1) * hb
            hstep = tb - ta
            nsub = substeps(ta, hstep, y, c, lift, kinds, diam, cd)
            hs = hstep / nsub
            for q in range(nsub):
                th = ta + q * hs
                rk4_step(th, y, hs, c, aux, lift, kinds, diam, cd, k1, k2, k3, k4, tmp, diag, ynew)
                if q == 0:
                    for i in range(N_DIAG):
                        tr_diag[row, i] = diag[i]
                for i in range(n):
                    y[i] = ynew[i]
            total += nsub
            theta = tb
            row += 1
            tr_theta[row] = theta
            for i in range(n):
                tr_y[row, i] = y[i]
        if s == soc_seg:
            start_combustion(y, theta, c, aux)
    rhs(theta, y, c, aux, lift, kinds, diam, cd, dummy, diag)
    for i in range(N_DIAG):
        tr_diag[row, i] = diag[i]
    keep(own, diag_own)
    return total
